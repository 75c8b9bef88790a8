"""The one error type of the ONNX import/export code (kept apart to avoid import cycles)."""
from __future__ import annotations


class OnnxError(ValueError):
    """An ONNX file that cannot be read, converted, evaluated or exported.

    Messages start with the file name and name the node, operator or tensor at fault,
    e.g. ``net.onnx: unsupported operator(s): Conv (node 'conv1'), LSTM``.
    """
