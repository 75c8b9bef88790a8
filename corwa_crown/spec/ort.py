"""Evaluate an ONNX file as written, with onnxruntime (the reference for every check).

Sessions are cached per (absolute path, modification time, size), so re-writing a
file at the same path gives a fresh session.  Files whose input has a fixed batch
dimension of 1 (ACAS Xu: ``[1, 1, 1, 5]``) are evaluated one sample at a time:
building a batched copy would also need every batch-1 Reshape constant rewritten.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Tuple, Union

import numpy as np

from .onnx_error import OnnxError

try:  # onnxruntime is a hard dependency, but give a clear error if it is missing
    import onnxruntime as _ort
except ImportError as exc:  # pragma: no cover - environment problem
    _ort = None
    _ORT_IMPORT_ERROR = exc

_CACHE_SIZE = 32
_cache: "OrderedDict[Tuple[str, int, int], object]" = OrderedDict()

_ORT_DTYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64,
               "tensor(float16)": np.float16}


def _session_options():
    opts = _ort.SessionOptions()
    # The machine is shared by several processes: one thread each.
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return opts


def ort_session(path: Union[str, os.PathLike]):
    """Cached ``onnxruntime.InferenceSession`` for ``path`` (CPU provider).

    Raises OnnxError (naming the file) if it is missing or onnxruntime refuses it.
    """
    if _ort is None:  # pragma: no cover
        raise OnnxError(f"onnxruntime is not importable: {_ORT_IMPORT_ERROR}")
    p = Path(path).resolve()
    try:
        st = p.stat()
    except OSError as exc:
        raise OnnxError(f"{path}: cannot read file ({exc.strerror})") from None
    key = (str(p), st.st_mtime_ns, st.st_size)
    sess = _cache.get(key)
    if sess is not None:
        _cache.move_to_end(key)
        return sess
    try:
        sess = _ort.InferenceSession(str(p), sess_options=_session_options(),
                                     providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception classes
        raise OnnxError(f"{path}: onnxruntime cannot load the file: {exc}") from None
    # Drop stale sessions for the same path (the file was rewritten).
    for k in [k for k in _cache if k[0] == key[0]]:
        del _cache[k]
    _cache[key] = sess
    while len(_cache) > _CACHE_SIZE:
        _cache.popitem(last=False)
    return sess


def _run(sess, name: str, out_name: str, feed: dict) -> np.ndarray:
    try:
        return np.asarray(sess.run([out_name], feed)[0])
    except Exception as exc:  # onnxruntime's own exception classes
        raise OnnxError(f"{name}: onnxruntime failed to evaluate the graph: {exc}") from None


def run_onnx(path_or_session, x: np.ndarray) -> np.ndarray:
    """Evaluate the original ONNX file on a batch of flat inputs.

    path_or_session: a file path or an ``onnxruntime.InferenceSession`` with one input
    and (at least) one output; the first output is returned.
    x: (N, n_in) float array (any float dtype; cast to the file's input type).
    Returns (N, n_out) float64, each row the flattened output for that row of x.
    """
    if isinstance(path_or_session, (str, os.PathLike)):
        sess, name = ort_session(path_or_session), str(path_or_session)
    else:
        sess, name = path_or_session, "<session>"
    inputs = sess.get_inputs()
    if len(inputs) != 1:
        raise OnnxError(f"{name}: expected one graph input, onnxruntime sees "
                        f"{[i.name for i in inputs]}")
    inp = inputs[0]
    dtype = _ORT_DTYPES.get(inp.type)
    if dtype is None:
        raise OnnxError(f"{name}: input '{inp.name}' has non-float type {inp.type}")
    shape = list(inp.shape)
    if not shape:
        raise OnnxError(f"{name}: input '{inp.name}' is a scalar; expected a batch dimension")
    inner = shape[1:]
    if not all(isinstance(d, int) and d > 0 for d in inner):
        raise OnnxError(f"{name}: input '{inp.name}' has unresolved non-batch dimensions {shape}")
    n_in = int(np.prod(inner)) if inner else 1
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != n_in:
        raise OnnxError(f"{name}: expected x of shape (N, {n_in}), got {x.shape}")
    x = np.ascontiguousarray(x, dtype=dtype)
    n = x.shape[0]
    out_name = sess.get_outputs()[0].name
    batch = shape[0]
    if isinstance(batch, int) and batch > 0:
        if batch != 1:
            raise OnnxError(f"{name}: input '{inp.name}' has a fixed batch dimension {batch}; "
                            "only 1 or a symbolic batch dimension is supported")
        rows = [_run(sess, name, out_name, {inp.name: x[i:i + 1].reshape([1] + inner)})
                .reshape(-1) for i in range(n)]
        if n == 0:
            return np.zeros((0, 0), dtype=np.float64)
        return np.stack(rows).astype(np.float64)
    y = _run(sess, name, out_name, {inp.name: x.reshape([n] + inner)})
    if y.ndim == 0 or y.shape[0] != n:
        raise OnnxError(f"{name}: output '{out_name}' has shape {y.shape} for a batch of {n}")
    return y.reshape(n, -1).astype(np.float64)
