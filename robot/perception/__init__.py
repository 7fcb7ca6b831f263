"""Perception stages. Each exposes a pure function of a frame, run on the compute pool."""
