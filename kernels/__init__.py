"""Pure numerics for perception: no I/O and no imports from the rest of the project.

Every kernel has a public wrapper that validates shape, dtype and contiguity with a clear
error, and a slow, obviously-correct reference beside it that the tests compare against.
"""
