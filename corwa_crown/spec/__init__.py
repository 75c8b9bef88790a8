"""Specifications, VNN-LIB and ONNX input/output."""
from .spec import Case, Spec, SpecError, Term
from .vnnlib import VnnlibError, format_vnnlib, parse_vnnlib, read_vnnlib, write_vnnlib
from .onnx_error import OnnxError

__all__ = ["Case", "Spec", "SpecError", "Term", "VnnlibError", "format_vnnlib", "parse_vnnlib",
           "read_vnnlib", "write_vnnlib", "OnnxError"]
