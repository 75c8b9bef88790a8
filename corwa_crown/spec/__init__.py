"""Specifications, VNN-LIB and ONNX input/output."""
from .spec import Case, Spec, SpecError, Term

__all__ = ["Case", "Spec", "SpecError", "Term"]
