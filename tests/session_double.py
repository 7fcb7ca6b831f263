"""A wrapper around an onnxruntime session that records what it was run on, for the tests
that check how often and on which shapes the firmware runs a model."""

from __future__ import annotations

import numpy as np


class CountingSession:
    """An onnxruntime session that counts its runs and the shapes it was given."""

    def __init__(self, session: object) -> None:
        self.session = session
        self.shapes: list[dict[str, tuple[int, ...]]] = []

    def run(self, outputs: object, feeds: dict[str, np.ndarray]) -> object:
        self.shapes.append({name: array.shape for name, array in feeds.items()})
        return self.session.run(outputs, feeds)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self.session, name)
