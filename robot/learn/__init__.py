"""Training: datasets rendered from the simulator or read from folders of real images, the five
models of the seeds (``place``, ``classifier``, ``segment``, ``position``, ``detector``), their
ONNX export and model cards (docs/models.md).

Needs the ``train`` extra (PyTorch); nothing under ``robot/`` outside this package imports it.
"""
