"""Export a torch module on flat inputs to ONNX (one input "X", one output "Y").

Uses the TorchScript exporter (``dynamo=False``): the dynamo exporter writes opset 20,
puts weights in a side ``.onnx.data`` file and rewrites Softplus as Greater+Where.
The file is checked with ``onnx.checker`` and, with ``check=True``, compared with the
module through onnxruntime before this returns.
"""
from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path
from typing import Union

import numpy as np
import torch

from .onnx_error import OnnxError
from .ort import run_onnx

__all__ = ["export_onnx"]

INPUT_NAME = "X"
OUTPUT_NAME = "Y"


class _Flat(torch.nn.Module):
    """Makes any module output (N, n_out)."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.inner(x)
        return y.unsqueeze(1) if y.dim() == 1 else torch.flatten(y, 1)


def export_onnx(module: torch.nn.Module, n_in: int, path: Union[str, os.PathLike],
                opset: int = 17, check: bool = True, n_check: int = 64, seed: int = 0,
                tol: float = 1e-5, dtype: torch.dtype = torch.float32) -> None:
    """Write ``module`` (x: (N, n_in) -> (N, n_out)) to ``path`` as float32 ONNX
    (``dtype=torch.float64``: a float64 graph, for queries whose margins are below
    float32 resolution; then compare with a tolerance such as 1e-12).

    The graph has one input "X" of shape (N, n_in) and one output "Y" of shape
    (N, n_out), N dynamic.  The module is exported from a float32 copy in eval mode
    (the original is not modified).  check: compare onnxruntime with the float32 module
    on zeros plus n_check inputs uniform in [-1, 1]; raise OnnxError if any output
    differs by more than tol * max(1, |torch|).
    """
    import onnx

    path = os.fspath(path)
    if not isinstance(n_in, int) or n_in < 1:
        raise OnnxError(f"{path}: n_in must be a positive int, got {n_in!r}")
    try:
        m = copy.deepcopy(module).to(dtype).eval()
    except Exception as exc:  # e.g. modules holding locks or generators
        raise OnnxError(f"{path}: cannot copy the module for export "
                        f"({type(exc).__name__}: {exc})") from None
    x0 = torch.zeros(2, n_in, dtype=dtype)
    try:
        with torch.no_grad():
            y0 = m(x0)
    except Exception as exc:
        raise OnnxError(f"{path}: the module fails on a (2, {n_in}) input "
                        f"({type(exc).__name__}: {exc})") from None
    if y0.dim() == 0 or y0.shape[0] != 2:
        raise OnnxError(f"{path}: module output shape {tuple(y0.shape)} for a batch of 2 does "
                        "not start with the batch dimension")
    if y0.dim() != 2:
        m = _Flat(m)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about Python ints in shapes
        try:
            example = (torch.rand(2, n_in, generator=torch.Generator().manual_seed(seed)) * 2 - 1).to(dtype)
            torch.onnx.export(m, (example,), path, dynamo=False,
                              input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                              dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}},
                              opset_version=opset, do_constant_folding=True)
        except Exception as exc:
            raise OnnxError(f"{path}: torch.onnx.export failed: {type(exc).__name__}: "
                            f"{exc}") from None
    try:
        onnx.checker.check_model(onnx.load(path), full_check=True)
    except Exception as exc:
        raise OnnxError(f"{path}: exported file fails onnx.checker: {exc}") from None
    if check:
        rng = np.random.default_rng(seed)
        x = np.concatenate([np.zeros((1, n_in)), rng.uniform(-1, 1, size=(n_check, n_in))])
        with torch.no_grad():
            ref = m(torch.as_tensor(x, dtype=dtype)).double().numpy()
        got = run_onnx(path, x)
        if got.shape != ref.shape:
            raise OnnxError(f"{path}: onnxruntime gives shape {got.shape}, torch {ref.shape}")
        err = np.abs(got - ref) / np.maximum(1.0, np.abs(ref))
        if not np.all(np.isfinite(got) == np.isfinite(ref)) or float(np.nanmax(err)) > tol:
            raise OnnxError(f"{path}: onnxruntime differs from the torch module by "
                            f"{float(np.nanmax(err)):.3g} (relative; tolerance {tol})")
