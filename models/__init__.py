"""The learned models: ONNX files with a model card (JSON) beside each, run by onnxruntime.

The training code needs the ``train`` extra (PyTorch); the runtime never imports it.
"""
