"""The project's only door to auto_LiRPA 0.3: compatibility/soundness patches + CrownBounder.

auto_LiRPA 0.3 targets torch < 1.13 and numpy 1; here (torch 2.13, numpy 2) it does not even
import, and several of its rules are unsound.  Each fix is idempotent, guarded so it does
nothing where not needed, and named by a letter (A-L as in
shared/notes/auto_lirpa-0.3-on-torch-2.13.md, M-O found while testing this module):

  A  torch.onnx.symbolic_helper._set_opset_version removed          import fails
  B  numpy.lib.arraysetops removed in numpy 2                         import fails
  C  torch._C.Node.__getitem__ removed                                graph parsing fails
  D  torch._six removed (BoundedModule.register_parameter uses it)
  E  nn.Module._named_members gained remove_duplicate                 CROWN via Slice/Mul/Div
  F  conv_mode 'patches' default crashes on relu(a - b)               default_bound_opts()
  G  graphs without parameters crash (parameters()[0].dtype)          CrownBounder
  H  alpha-CROWN without optimisable activations crashes -> CROWN     CrownBounder
  I  BoundDiv interval wrong when the numerator can be < 0; c / y      UNSOUND
     bounded as y / c in CROWN (refused); x / sqrt(.) evaluated as layer norm (refused)
  J  BoundReciprocal relaxation assumes y > 0 unchecked; casts IBP to float32   UNSOUND
  K  x ** 2 in CROWN (Cast(Constant) exponent has no bounds); Cast to DOUBLE gave float32
  L  Softplus has no linear relaxation (convex: tangent below, chord above)
  M  appdirs missing (--no-deps install); auto_LiRPA uses it for one path
  N  Gather/GatherElements backward overwrite repeated indices (x[:, [0, 0]])   UNSOUND
  O  IBP with a specification C crashes when the last node is MatMul (x @ buffer)
  Q  buffers are marked from_input (batch_dim 0), so CROWN crashes on x + buffer, relu(x - b)
  R  a (1, n) constant (e.g. ONNX Add with B of shape (1, n)) crashes CROWN's broadcasting
  P  BoundSqrt's upper tangent uses the slope of 1/sqrt (-x^-1.5 / 2)             UNSOUND;
     inputs that may be < 0 (NaN in the model) are refused
  S  BoundLog evaluates log(max(x, 1e-12)): refuse inputs whose lower bound is <= 1e-12

Nothing in site-packages is edited: shims go into sys.modules / attributes and methods of
auto_LiRPA classes are replaced after import.  For the tests that show each patch is needed,
patches can be switched off with apply_patches(skip={...}) or CORWA_LIRPA_SKIP_PATCHES="A,I"
(only effective before auto_LiRPA is first imported, i.e. in a fresh process).
Custom bounds for ONNX Clip / Min / Max are registered per BoundedModule (custom_ops()).
"""
from __future__ import annotations

import contextlib
import copy
import inspect
import math
import os
import sys
import types
import warnings
from typing import Dict, Iterable, Optional, Tuple

import torch

from corwa_crown.verify import lirpa_ops as rules
from corwa_crown.verify.lirpa_ops import (BoundResult, ClipBoundMixin, LirpaUnsupported,
                                          MaxBoundMixin, MinBoundMixin, default_dtype, no_nan)

ALL_PATCHES = frozenset("ABCDEFGHIJKLMNOPQRSTUV")
SKIP_ENV = "CORWA_LIRPA_SKIP_PATCHES"

_applied: set[str] = set()
_skipped: set[str] = set()
_imported = False


def skipped_patches() -> frozenset[str]:
    """Patch ids switched off in this process (from apply_patches(skip=...) or the env var)."""
    return frozenset(_skipped)


def applied_patches() -> frozenset[str]:
    """Patch ids that actually changed something in this process."""
    return frozenset(_applied)


def _env_skip() -> set[str]:
    raw = os.environ.get(SKIP_ENV, "")
    ids = {s.strip().upper() for s in raw.split(",") if s.strip()}
    bad = ids - ALL_PATCHES
    if bad:
        raise ValueError(f"{SKIP_ENV}={raw!r}: unknown patch ids {sorted(bad)}; known: {sorted(ALL_PATCHES)}")
    return ids


# --------------------------------------------------------------------------- pre-import patches
def _patch_A() -> bool:
    import torch.onnx.symbolic_helper as sh
    if hasattr(sh, "_set_opset_version"):
        return False
    try:  # torch >= 2.9 layout
        from torch.onnx._internal.torchscript_exporter._globals import GLOBALS
    except ImportError:  # pragma: no cover - older 2.x layout
        from torch.onnx._globals import GLOBALS

    def _set_opset_version(opset_version: int) -> None:
        # What the removed helper did: parse_graph relies on symbolic functions for opset 12.
        GLOBALS.export_onnx_opset_version = opset_version

    sh._set_opset_version = _set_opset_version
    return True


def _patch_B() -> bool:
    try:
        import numpy.lib.arraysetops  # noqa: F401
        return False
    except ImportError:
        pass
    import numpy as np
    shim = types.ModuleType("numpy.lib.arraysetops")
    shim.isin = np.isin  # auto_LiRPA only uses isin from it
    sys.modules["numpy.lib.arraysetops"] = shim
    return True


def _patch_C() -> bool:
    if hasattr(torch._C.Node, "__getitem__"):
        return False
    from torch.onnx.symbolic_helper import _node_get
    # parse_graph reads node attributes as n[k]; _node_get is the same polymorphic getter.
    torch._C.Node.__getitem__ = lambda self, key: _node_get(self, key)
    return True


def _patch_D() -> bool:
    if "torch._six" in sys.modules or hasattr(torch, "_six"):
        return False
    shim = types.ModuleType("torch._six")
    shim.string_classes = (str, bytes)  # the only name auto_LiRPA uses from torch._six
    sys.modules["torch._six"] = shim
    torch._six = shim
    return True


def _patch_M() -> bool:
    try:
        import appdirs  # noqa: F401
        return False
    except ImportError:
        pass
    shim = types.ModuleType("appdirs")

    def user_data_dir(appname: str | None = None, *args, **kwargs) -> str:
        # auto_LiRPA.utils only asks for user_data_dir('auto_LiRPA'); XDG default location.
        base = os.environ.get("XDG_DATA_HOME") or os.path.expanduser("~/.local/share")
        return os.path.join(base, appname) if appname else base

    shim.user_data_dir = user_data_dir
    sys.modules["appdirs"] = shim
    return True


# -------------------------------------------------------------------------- post-import patches
def _patch_E() -> bool:
    from auto_LiRPA.bound_general import BoundedModule
    orig = BoundedModule._named_members
    if "remove_duplicate" in inspect.signature(orig).parameters:
        return False

    def _named_members(self, get_members_fn, prefix="", recurse=True, remove_duplicate=True):
        # torch >= 2.0 named_parameters() passes remove_duplicate; the override only ever
        # de-duplicates, which is what remove_duplicate=True asks for anyway.
        return orig(self, get_members_fn, prefix, recurse)

    BoundedModule._named_members = _named_members
    return True


def _is_const(node) -> bool:
    from auto_LiRPA.bound_ops import BoundBuffers, BoundConstant, BoundParams
    from auto_LiRPA.operators.constant import BoundPrimConstant
    from auto_LiRPA.operators.dtype import BoundCast
    if isinstance(node, BoundCast):  # torch.clamp exports its limits as Cast(Constant)
        return all(_is_const(i) for i in node.inputs)
    if isinstance(node, BoundPrimConstant):  # an absent optional input (clamp without max)
        return True
    return isinstance(node, (BoundConstant, BoundBuffers)) or (
        isinstance(node, BoundParams) and node.perturbation is None)


def _patch_I() -> bool:
    from auto_LiRPA.operators.bivariate import BoundDiv
    from auto_LiRPA.operators.nonlinear import BoundSqrt
    if getattr(BoundDiv, "_corwa_patched", False):
        return False
    orig_forward = BoundDiv.forward
    orig_backward = BoundDiv.bound_backward

    def forward(self, x, y):
        if isinstance(self.inputs[1], BoundSqrt):
            # 0.3 silently evaluates any x / sqrt(.) as a layer-norm pattern.
            raise LirpaUnsupported(
                "x / sqrt(.) is mis-handled by auto_LiRPA 0.3 (evaluated as a layer-norm "
                "pattern); write x * torch.reciprocal(torch.sqrt(.)) instead")
        return orig_forward(self, x, y)

    def _check_den(self) -> None:
        if _is_const(self.inputs[0]) and not _is_const(self.inputs[1]):
            # 0.3 bounds const / y as y / const (bound_backward_constant divides by the
            # numerator's value): refuse rather than return a wrong bound.
            raise LirpaUnsupported(
                "const / perturbed division is bounded wrongly by auto_LiRPA 0.3; write it as "
                "const * torch.reciprocal(y) with y bounded away from 0")

    def bound_backward(self, last_lA, last_uA, x, y):
        _check_den(self)
        if self.is_constant_op and torch.any(torch.as_tensor(y.value) == 0):
            raise LirpaUnsupported("division by a constant that is 0")
        # Both-perturbed case goes through BoundReciprocal.bound_relax, which patch J guards.
        return orig_backward(self, last_lA, last_uA, x, y)

    def bound_forward(self, dim_in, x, y):
        raise LirpaUnsupported("forward-mode bounds through Div are not checked; use CROWN/IBP")

    BoundDiv.forward = forward
    BoundDiv.interval_propagate = rules.div_interval
    BoundDiv.bound_backward = bound_backward
    BoundDiv.bound_forward = bound_forward
    BoundDiv._corwa_patched = True
    return True


def _patch_J() -> bool:
    from auto_LiRPA.operators.nonlinear import BoundReciprocal
    if getattr(BoundReciprocal, "_corwa_patched", False):
        return False
    BoundReciprocal.bound_relax = rules.reciprocal_bound_relax
    BoundReciprocal.interval_propagate = rules.reciprocal_interval
    BoundReciprocal._corwa_patched = True
    return True


def _patch_L() -> bool:
    from auto_LiRPA.operators.activation import BoundActivation, BoundSoftplus
    if BoundSoftplus.bound_relax is not BoundActivation.bound_relax:
        return False  # a future version has its own relaxation
    BoundSoftplus.bound_relax = rules.softplus_bound_relax
    return True


def _patch_K() -> bool:
    from auto_LiRPA.operators.dtype import BoundCast
    from auto_LiRPA.operators.nonlinear import BoundPow
    if getattr(BoundPow, "_corwa_patched", False):
        return False
    orig_pow = BoundPow.bound_backward
    orig_cast_init = BoundCast.__init__

    def pow_backward(self, last_lA, last_uA, x, y):
        if getattr(y, "lower", None) is None and not y.perturbed:
            val = getattr(y, "forward_value", None)
            if val is None:  # e.g. Cast(Constant): evaluate it from its constant inputs
                val = y.forward(*[getattr(i, "value", None) for i in y.inputs])
            y.lower = y.upper = val  # a constant exponent is its own bound
        return orig_pow(self, last_lA, last_uA, x, y)

    def cast_init(self, attr, inputs, output_index, options):
        orig_cast_init(self, attr, inputs, output_index, options)
        if self.to == 11:  # ONNX TensorProto.DOUBLE
            self.type = torch.float64

    BoundPow.bound_backward = pow_backward
    BoundCast.__init__ = cast_init
    BoundPow._corwa_patched = True
    return True


def _patch_N() -> bool:
    from auto_LiRPA.operators.shape import BoundGather, BoundGatherElements
    if getattr(BoundGather, "_corwa_patched", False):
        return False
    orig_gather = BoundGather.bound_backward

    def gather_backward(self, last_lA, last_uA, x, indices):
        if self.indices.ndim == 0 or not all(
                A is None or isinstance(A, torch.Tensor) for A in (last_lA, last_uA)):
            return orig_gather(self, last_lA, last_uA, x, indices)  # single index: no clash
        return rules.gather_backward_dense(self, last_lA, last_uA)

    BoundGather.bound_backward = gather_backward
    BoundGatherElements.bound_backward = rules.gather_elements_backward
    BoundGather._corwa_patched = True
    return True


def _patch_O() -> bool:
    from auto_LiRPA.operators.linear import BoundLinear, BoundMatMul
    orig = BoundMatMul.interval_propagate
    if "C" in inspect.signature(orig).parameters:
        return False

    def interval_propagate(self, *v, C=None):
        # IBP_general merges C into a final BoundLinear (BoundMatMul is a subclass) by
        # passing C=; the MatMul override did not take it.  Interval first, then C.
        lower, upper = orig(self, *v)
        if C is None:
            return lower, upper
        return BoundLinear.interval_propagate(None, (lower, upper), C=C)

    BoundMatMul.interval_propagate = interval_propagate
    return True


def _patch_P() -> bool:
    from auto_LiRPA.operators.nonlinear import BoundSqrt
    if getattr(BoundSqrt, "_corwa_patched", False):
        return False
    BoundSqrt.bound_backward = rules.sqrt_bound_backward
    BoundSqrt.interval_propagate = rules.sqrt_interval
    BoundSqrt._corwa_patched = True
    return True


def _patch_Q() -> bool:
    from auto_LiRPA.operators.leaf import BoundBuffers
    if getattr(BoundBuffers, "_corwa_patched", False):
        return False
    orig_init = BoundBuffers.__init__

    def __init__(self, ori_name, value, perturbation=None):
        orig_init(self, ori_name, value, perturbation)
        # A registered buffer is a constant of the model, like an unperturbed parameter
        # (BoundParams does exactly this); BoundInput's default treats it as batch data.
        # Exception: a (1, ...) buffer already broadcasts like a batch row, and only works
        # that way in 0.3's broadcast_backward, so it keeps the old treatment.
        self.corwa_batch_row = value.dim() >= 2 and value.shape[0] == 1
        if not self.corwa_batch_row:
            self.from_input = False

    def infer_batch_dim(self, batch_size, *x):
        return orig_infer(self, batch_size, *x) if self.corwa_batch_row else -1

    orig_infer = BoundBuffers.infer_batch_dim
    BoundBuffers.__init__ = __init__
    BoundBuffers.infer_batch_dim = infer_batch_dim
    BoundBuffers._corwa_patched = True
    return True


def _patch_R() -> bool:
    from auto_LiRPA.operators.base import Bound
    if getattr(Bound, "_corwa_patched_bcast", False):
        return False
    orig = Bound.broadcast_backward

    def broadcast_backward(self, A, x):
        if isinstance(A, torch.Tensor) and x.batch_dim == -1 and self.batch_dim == 0:
            out = rules.const_row_backward(A, x.output_shape)
            if out is not None:
                return out
        return orig(self, A, x)

    Bound.broadcast_backward = broadcast_backward
    Bound._corwa_patched_bcast = True
    return True


def _patch_S() -> bool:
    from auto_LiRPA.operators.base import epsilon
    from auto_LiRPA.operators.nonlinear import BoundLog
    if getattr(BoundLog, "_corwa_patched", False):
        return False
    orig_relax, orig_ibp = BoundLog.bound_relax, BoundLog.interval_propagate

    def _check(lower: torch.Tensor, what: str) -> None:
        # Above epsilon, 0.3's clamp in forward() is inactive, so its rules bound true log.
        rules._require(lower > epsilon, f"{what}: log of a value whose lower bound "
                                        f"{float(lower.min()):.3g} is not > {epsilon}")

    def bound_relax(self, x):
        _check(x.lower, "CROWN")
        return orig_relax(self, x)

    def interval_propagate(self, *v):
        if not self.loss_fusion:
            _check(v[0][0], "IBP")
        return orig_ibp(self, *v)

    BoundLog.bound_relax = bound_relax
    BoundLog.interval_propagate = interval_propagate
    BoundLog._corwa_patched = True
    return True


_TABLES: dict = {}


def _patch_T() -> bool:
    """T (speed, not soundness): S-shaped activations (Tanh, Sigmoid, Atan) rebuild the same
    tangent tables in every node (~0.4 s each, ~90% of building a condition module with six
    tanh layers).  The tables depend only on the function, x_limit, dtype and device, so
    compute them once per key and hand each node its own copy."""
    from auto_LiRPA.operators.activation import BoundTanh
    if getattr(BoundTanh, "_corwa_cached_tables", False):
        return False
    orig = BoundTanh.precompute_relaxation

    def precompute_relaxation(self, name, func, dfunc, x_limit=500):
        key = (type(self).__name__, name, float(x_limit), torch.get_default_dtype(), str(self.device))
        if key not in _TABLES:
            orig(self, name, func, dfunc, x_limit)
            _TABLES[key] = (self.x_limit, self.step_pre, self.num_points_pre,
                            self.d_lower.clone(), self.d_upper.clone())
            return
        self.x_limit, self.step_pre, self.num_points_pre, dl, du = _TABLES[key]
        self.d_lower, self.d_upper = dl.clone(), du.clone()

    BoundTanh.precompute_relaxation = precompute_relaxation
    BoundTanh._corwa_cached_tables = True
    BoundTanh._corwa_uncached_precompute = orig  # for the test that compares both
    return True


_SIN_TABLES: dict = {}


def _patch_U() -> bool:
    """U (soundness): 0.3's Sin/Cos relaxation (BoundSin.bound_relax_impl, which BoundCos
    calls on x + pi/2) interpolates tangent lines between the entries of a lookup table, and
    the interpolated lines cut the curve: measured on 200,000 random intervals in float64,
    23 % of the lines violated by up to 5.2e-6 (widths up to 3 rad), 38 % by up to 8.8e-6
    (widths up to 14 rad).  Each line is now shifted until it
    bounds sin exactly (lirpa_ops.sin_line_shift).  The tables are also class attributes
    built in the dtype of the first Sin node of the process, so a float32 bounder built
    after a float64 one failed with a dtype error; they are now kept per dtype."""
    from auto_LiRPA.operators.nonlinear import BoundSin
    if getattr(BoundSin, "_corwa_patched", False):
        return False
    orig = BoundSin.bound_relax_impl
    names = ("xl_lower_tb", "xl_upper_tb", "xu_lower_tb", "xu_upper_tb")
    makers = (BoundSin.get_lower_left_bound, BoundSin.get_upper_left_bound,
              BoundSin.get_lower_right_bound, BoundSin.get_upper_right_bound)

    def use_tables(self, like: torch.Tensor) -> None:
        key = (like.dtype, str(like.device))
        if key not in _SIN_TABLES:
            x = torch.linspace(0, 2 * math.pi, BoundSin.n_table_entries, dtype=like.dtype,
                               device=like.device)
            _SIN_TABLES[key] = (x, tuple([t.to(like.device) for t in f(x)] for f in makers))
        x, tabs = _SIN_TABLES[key]
        self.all_table_x = x
        for name, tab in zip(names, tabs):
            setattr(BoundSin, name, tab)

    def bound_relax_impl(self, lb, ub):
        use_tables(self, lb)
        lw, lbias, uw, ubias = orig(self, lb, ub)
        lw, lbias = rules.sin_line_shift(lw, lbias, lb, ub, lower=True)
        uw, ubias = rules.sin_line_shift(uw, ubias, lb, ub, lower=False)
        return lw, lbias, uw, ubias

    BoundSin.bound_relax_impl = bound_relax_impl
    BoundSin._corwa_patched = True
    BoundSin._corwa_unpatched_relax_impl = orig  # for the test that shows the violation
    return True


# Attributes auto_LiRPA sets on every node in every backward pass (lA, uA, bounded ... for
# all nodes, each call); never parameters, buffers or submodules.
_FAST_ATTRS = frozenset({"bounded", "lA", "uA", "zero_lA_mtx", "zero_uA_mtx", "perturbed",
                         "zero_backward_coeffs_l", "zero_backward_coeffs_u", "used",
                         "prior_checked", "interval", "lower", "upper"})


def _patch_V() -> bool:
    """V (speed, not soundness): nn.Module.__setattr__ checks every value against Parameter,
    Module and the buffer dict; 0.3 sets the attributes above on every node of the graph in
    every backward pass (about 9,000 calls per CROWN bound of the 6-D closed loop; 23 % of
    a profiled search).  Values that are None, bool, tuples or plain tensors go straight to
    the instance dict for those names; anything else takes the normal path."""
    from auto_LiRPA.operators.base import Bound
    if getattr(Bound, "_corwa_fast_setattr", False):
        return False
    slow = torch.nn.Module.__setattr__
    plain = (type(None), bool, tuple, torch.Tensor)

    def __setattr__(self, name, value):
        if name in _FAST_ATTRS and type(value) in plain:
            self.__dict__[name] = value
        else:
            slow(self, name, value)

    Bound.__setattr__ = __setattr__
    Bound._corwa_fast_setattr = True
    return True


_PRE = {"A": _patch_A, "B": _patch_B, "C": _patch_C, "D": _patch_D, "M": _patch_M}
_POST = {"E": _patch_E, "I": _patch_I, "J": _patch_J, "K": _patch_K, "L": _patch_L, "N": _patch_N, "O": _patch_O,
         "P": _patch_P, "Q": _patch_Q,
         "R": _patch_R, "S": _patch_S, "T": _patch_T, "U": _patch_U, "V": _patch_V}


def apply_patches(skip: Iterable[str] | None = None) -> frozenset[str]:
    """Apply all patches (except ``skip`` and those named in $CORWA_LIRPA_SKIP_PATCHES), then
    import auto_LiRPA.  Idempotent.  Returns the set of patch ids applied in this process.

    skip only has an effect on the first call in a process (auto_LiRPA is imported once).
    """
    global _imported
    if _imported:
        return frozenset(_applied)
    sk = {s.upper() for s in (skip or ())} | _env_skip()
    bad = sk - ALL_PATCHES
    if bad:
        raise ValueError(f"apply_patches(skip=...): unknown patch ids {sorted(bad)}")
    _skipped.update(sk)
    for pid, fn in _PRE.items():
        if pid not in sk and fn():
            _applied.add(pid)
    # auto_LiRPA 0.3 decorates helpers with @torch.jit.script at import, and torch 2.13 warns
    # that torch.jit.script is deprecated: once per process, on every corwa command, about
    # code we cannot change.  auto_LiRPA also calls warnings.simplefilter("once") while it
    # is imported, which would override a filter set here; so the import's warnings are
    # recorded and all but that one message are re-issued under the normal filters.
    with warnings.catch_warnings(record=True) as caught:
        import auto_LiRPA  # noqa: F401  (may raise if a needed pre-import patch was skipped)
    for w in caught:
        if issubclass(w.category, DeprecationWarning) and "`torch.jit.script` is deprecated" in str(w.message):
            continue
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    _imported = True
    for pid, fn in _POST.items():
        if pid not in sk and fn():
            _applied.add(pid)
    _applied.update({"F", "G", "H"} - sk)  # applied by default_bound_opts / CrownBounder
    return frozenset(_applied)


def default_bound_opts() -> dict:
    """bound_opts every BoundedModule of ours starts from (patch F and alpha-CROWN settings)."""
    opts: dict = {
        # The notes: sparse alpha layouts fail on condition modules with a ReLU policy.
        "sparse_spec_alpha": False,
        "sparse_features_alpha": False,
    }
    if "F" not in _skipped:
        opts["conv_mode"] = "matrix"  # 'patches' (0.3 default) crashes on relu(a - b)
    return opts


# ============================================================================== the bounder
apply_patches()  # at import, before anything below touches auto_LiRPA

from auto_LiRPA import BoundedModule, BoundedTensor  # noqa: E402
from auto_LiRPA.operators.activation import BoundRelu  # noqa: E402
from auto_LiRPA.perturbations import PerturbationLpNorm  # noqa: E402

METHODS = ("ibp", "crown", "crown+ibp", "alpha-crown", "crown-flip")


class AlphaUnavailable(RuntimeError):
    """alpha-CROWN failed inside auto_LiRPA on this graph (no bound was computed)."""
    alpha_unavailable = True  # what bab checks (it does not import this module)


class CrownBounder:
    """CROWN / IBP lower bounds of a fixed model over batches of input boxes.

    model maps (N, n_in) -> (N, n_out).  A deep copy in ``dtype`` is wrapped once in an
    auto_LiRPA BoundedModule (built from a batch-1 example); bound() then accepts any N.
    intersect_ibp: CROWN-type methods first run IBP and use its node intervals as reference
    bounds (tighter-of-both for intermediate nodes; costs one IBP pass per call).
    """

    def __init__(self, model: torch.nn.Module, n_in: int, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, bound_opts: dict | None = None,
                 intersect_ibp: bool = True):
        if not isinstance(n_in, int) or n_in < 1:
            raise ValueError(f"CrownBounder: n_in must be a positive int, got {n_in!r}")
        self.n_in = n_in
        self.intersect_ibp = intersect_ibp
        self.device = torch.device(device)
        self.dtype = dtype
        self.model = copy.deepcopy(model).to(device=self.device, dtype=dtype).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        example = torch.zeros(1, n_in, device=self.device, dtype=dtype)
        with torch.no_grad():
            out = self.model(example)
        if out.dim() != 2 or out.shape[0] != 1:
            raise ValueError(f"CrownBounder: model must map (N, {n_in}) -> (N, n_out); "
                             f"got output shape {tuple(out.shape)} for a (1, {n_in}) input")
        self.n_out: int = int(out.shape[1])
        opts = default_bound_opts()
        opts.update(bound_opts or {})
        self.bound_opts = opts
        with default_dtype(dtype):
            self.lirpa = BoundedModule(self.model, example, bound_opts=opts,
                                       device=self.device, custom_ops=custom_ops())
        self.lirpa.eval()
        if "G" not in _skipped and not any(True for _ in self.lirpa.parameters()):
            # G: auto_LiRPA reads list(self.parameters())[0].dtype when building sparse
            # specification matrices; give parameter-free graphs an unused anchor parameter.
            self.lirpa.register_parameter(
                "corwa_dtype_anchor",
                torch.nn.Parameter(torch.zeros((), device=self.device, dtype=dtype),
                                   requires_grad=False))
        self._input_name = self.lirpa.input_name[0]
        self._output_name = self.lirpa.output_name[0]
        # G/H: alpha-CROWN only has something to optimise with ReLU/Tanh/Sigmoid-like nodes.
        self.has_optimizable = ("H" in _skipped) or len(self.lirpa.optimizable_activations) > 0
        self._chain: Optional[Tuple[Optional[list], str]] = None   # relu_chain(), once
        self._head: Optional[tuple] = None                         # quad_head(), once
        self._last: Optional[tuple] = None    # (lo, hi, intermediate bounds) of the last CROWN pass

    # ---------------------------------------------------------------- helpers
    def _check_box(self, lo: torch.Tensor, hi: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        if lo.dim() != 2 or lo.shape != hi.shape or lo.shape[1] != self.n_in:
            raise ValueError(f"CrownBounder: lo, hi must both be (N, {self.n_in}); "
                             f"got {tuple(lo.shape)} and {tuple(hi.shape)}")
        lo = lo.detach().to(device=self.device, dtype=self.dtype)
        hi = hi.detach().to(device=self.device, dtype=self.dtype)
        if not bool(torch.all(torch.isfinite(lo) & torch.isfinite(hi))):
            bad = int((~(torch.isfinite(lo) & torch.isfinite(hi))).any(dim=1).nonzero()[0])
            raise ValueError(f"CrownBounder: box {bad} has a non-finite bound")
        if not bool(torch.all(lo <= hi)):
            bad = int((lo > hi).any(dim=1).nonzero()[0])
            raise ValueError(f"CrownBounder: box {bad} has lo > hi")
        return lo, hi

    def _check_C(self, C: Optional[torch.Tensor], N: int) -> Optional[torch.Tensor]:
        if C is None:
            return None
        C = C.to(device=self.device, dtype=self.dtype)
        if C.dim() == 2:
            C = C.unsqueeze(0).expand(N, *C.shape)
        if C.dim() != 3 or C.shape[0] != N or C.shape[2] != self.n_out:
            raise ValueError(f"CrownBounder: C must be (m, {self.n_out}) or (N={N}, m, "
                             f"{self.n_out}); got {tuple(C.shape)}")
        return C

    def _bounded_input(self, lo: torch.Tensor, hi: torch.Tensor):
        ptb = PerturbationLpNorm(norm=float("inf"), x_L=lo, x_U=hi)
        return BoundedTensor((lo + hi) / 2, ptb)

    def _ibp_pass(self, x, Cm: Optional[torch.Tensor]):
        """IBP lower bound of C f (N, m) and {node name: (lower, upper)} of perturbed nodes."""
        with torch.no_grad():
            lb, _ = self.lirpa.compute_bounds(x=(x,), C=Cm, method="IBP", bound_upper=False)
        refs = rules.node_intervals(self.lirpa)
        return no_nan(lb.detach()), refs

    def _alpha_bounds(self, kwargs: Dict, alpha_iters: Optional[int]):
        """compute_bounds with alpha-CROWN, working around 0.3's alpha bookkeeping.

        On some graphs (the platoon condition modules) 0.3 fails mid-optimisation: it
        asks for the alpha of a start node it never created (KeyError; its set-up pass
        runs without our IBP reference bounds, so the two passes disagree on which
        neurons are unstable), multiplies tensors of two batch sizes (RuntimeError), or
        indexes an alpha of batch size 1 with a box index (IndexError in
        _update_optimizable_activations: the learned platoon demo's barrier_3 query).
        Then this retries without reference bounds, and where that fails too it raises
        AlphaUnavailable (the caller keeps its CROWN bound).  Nothing is remembered
        between calls, so one call's result does not depend on earlier calls.
        """
        opt = self.lirpa.bound_opts["optimize_bound_args"]
        saved = opt["iteration"]
        opt["iteration"] = saved if alpha_iters is None else int(alpha_iters)
        tries = [kwargs]
        if "reference_bounds" in kwargs:
            tries.append({k: v for k, v in kwargs.items() if k != "reference_bounds"})
        try:
            for i, kw in enumerate(tries):
                try:
                    return self.lirpa.compute_bounds(**kw)
                except (KeyError, RuntimeError, IndexError) as exc:  # (DeadlineExceeded is a BaseException)
                    # leave no node in the 'opt'/'init' stage: later CROWN calls would
                    # otherwise try to use the half-built alphas
                    for node in self.lirpa.optimizable_activations:
                        node.opt_end()
                    if i == len(tries) - 1:
                        raise AlphaUnavailable(f"auto_LiRPA 0.3 alpha-CROWN failed ({exc!r})") from exc
        finally:
            opt["iteration"] = saved

    @contextlib.contextmanager
    def _flipped_relu_slopes(self):
        """Every ReLU node's CROWN lower slope for the duration: the other one of {0, 1} than
        auto_LiRPA's adaptive choice (0.3's "reversed-adaptive": 1 where u < -l).  Any slope
        in [0, 1] is a sound lower relaxation of relu, so the bound stays sound; it is
        tighter for a row whose binding side of a kink is the one adaptive gives up."""
        nodes = [n for n in self.lirpa.modules() if isinstance(n, BoundRelu)]
        saved = [n.relu_options for n in nodes]
        for n in nodes:
            n.relu_options = "reversed-adaptive"
        try:
            yield
        finally:
            for n, o in zip(nodes, saved):
                n.relu_options = o

    def relu_chain(self) -> Tuple[Optional[list], str]:
        """The model as affine maps between ReLUs, [(W_k, b_k)] in float64 numpy (the last
        one has no ReLU after it), or (None, why not).

        Walks the BoundedModule graph: every node that depends on the input must take it
        from the node before (a chain, no skips) and be a ReLU or one of the affine
        operators below.  Each affine node's map is read numerically (the node applied to
        0 and to the unit vectors), so Gemm's transposes, broadcasting and reshapes need no
        rules of their own; consecutive maps are folded.  The result is checked against
        the model on random points (relative error <= 1e-12) before it is returned.
        """
        if self._chain is None:
            self._chain = self._relu_chain()
        return self._chain

    def _relu_chain(self) -> Tuple[Optional[list], str]:
        affine = {"BoundReshape", "BoundFlatten", "BoundUnsqueeze", "BoundSqueeze", "BoundSub",
                  "BoundAdd", "BoundMul", "BoundDiv", "BoundMatMul", "BoundLinear", "BoundNeg"}
        L = self.lirpa
        example = torch.zeros(1, self.n_in, device=self.device, dtype=self.dtype)
        try:
            with torch.no_grad(), default_dtype(self.dtype):
                L(example)
                nodes = [n for n in L._modules.values() if getattr(n, "from_input", False)]
                layers, prev = [], None
                M = torch.eye(self.n_in, dtype=torch.float64)
                c = torch.zeros(self.n_in, dtype=torch.float64)
                for n in nodes:
                    kind = type(n).__name__
                    if kind == "BoundInput":
                        if prev is not None:
                            return None, "more than one input"
                        prev = n
                        continue
                    pin = [i for i in n.inputs if getattr(i, "from_input", False)]
                    if len(pin) != 1 or pin[0] is not prev:
                        return None, f"{n.name} ({kind}) is not a chain step"
                    if kind == "BoundRelu":
                        layers.append((M, c))
                        k = M.shape[0]
                        M, c = torch.eye(k, dtype=torch.float64), torch.zeros(k, dtype=torch.float64)
                    elif kind == "BoundDiv" and n.inputs[0] is not pin[0]:
                        return None, f"{n.name} (BoundDiv) divides by the input: not affine"
                    elif kind in affine:
                        x0 = pin[0].forward_value
                        k = x0[0].numel()
                        basis = torch.cat([torch.zeros(1, k), torch.eye(k)]).to(x0.dtype)
                        args = [basis.reshape(k + 1, *x0.shape[1:]) if i is pin[0] else i.forward_value
                                for i in n.inputs]
                        out = n.forward(*args).reshape(k + 1, -1).to(torch.float64)
                        J = (out[1:] - out[0]).T          # (m, k)
                        M, c = J @ M, J @ c + out[0]
                    else:
                        return None, f"{n.name} ({kind}) is neither affine nor ReLU"
                    prev = n
                if prev is None or prev.name != L.final_name:
                    return None, "the output is not the end of the chain"
                layers.append((M, c))
                L(example)   # the numeric probes above changed nodes' stored shapes
        except Exception as exc:  # noqa: BLE001 - any surprise means: no chain, not a crash
            return None, f"{type(exc).__name__}: {exc}"
        # the check: the chain must be the model
        g = torch.Generator().manual_seed(0)
        x = torch.rand(64, self.n_in, generator=g, dtype=torch.float64) * 4 - 2
        with torch.no_grad():
            want = self.model.to(torch.float64)(x) if self.dtype != torch.float64 else self.model(x)
            if self.dtype != torch.float64:
                self.model.to(self.dtype)
        h = x
        for k, (W, b) in enumerate(layers):
            h = h @ W.T + b
            if k < len(layers) - 1:
                h = torch.relu(h)
        # float64 folding leaves about 1e-16 here (ACAS Xu: 5e-16); anything larger means the
        # chain is another function, and the LP would certify that one
        err = float((h - want).abs().max() / (1.0 + want.abs().max()))
        if not err <= 1e-12:
            return None, f"folded chain differs from the model (relative error {err:.2g})"
        return [(W.numpy(), b.numpy()) for W, b in layers], ""

    def quad_head(self):
        """(QuadHead, "") when the output is affine in products of two perturbed tensors
        (quad_graph.find_head), else (None, why not); computed once."""
        if self._head is None:
            from .quad_graph import find_head
            with torch.no_grad(), default_dtype(self.dtype):
                self.lirpa(torch.zeros(1, self.n_in, device=self.device, dtype=self.dtype))
                self._head = find_head(self.lirpa, self.n_in, self.dtype)
        return self._head

    def _keep_intermediates(self, lo: torch.Tensor, hi: torch.Tensor) -> None:
        """Remember the intermediate node bounds of the CROWN pass just made (sound bounds
        over these boxes), so that quad_bound on some of the same boxes need not recompute
        them (they are most of a leaf's CROWN cost)."""
        roots, final = set(self.lirpa.root_name), self.lirpa.final_name
        inter = {}
        for name, node in self.lirpa._modules.items():
            if name in roots or name == final or not getattr(node, "perturbed", False):
                continue
            l, u = getattr(node, "lower", None), getattr(node, "upper", None)
            if isinstance(l, torch.Tensor) and isinstance(u, torch.Tensor) and l.shape[:1] == lo.shape[:1]:
                # no copy needed: the next compute_bounds sets every node's bounds to None
                # before making new tensors, and _reusable hands out indexed copies
                inter[name] = (l.detach(), u.detach())
        self._last = (lo, hi, inter)

    def _reusable(self, lo: torch.Tensor, hi: torch.Tensor, rows, skip) -> Optional[dict]:
        """The kept intermediate bounds for boxes ``rows`` of the last CROWN pass, if those
        are exactly the boxes lo, hi; else None."""
        if rows is None or self._last is None:
            return None
        llo, lhi, inter = self._last
        rows = torch.as_tensor(rows, dtype=torch.long)
        if rows.numel() != lo.shape[0] or (rows.numel() and int(rows.max()) >= llo.shape[0]):
            return None
        if not (torch.equal(llo[rows], lo) and torch.equal(lhi[rows], hi)):
            return None
        return {k: (l[rows], u[rows]) for k, (l, u) in inter.items() if k not in skip}

    def _leaf_planes(self, lo: torch.Tensor, hi: torch.Tensor, names, rows=None) -> list:
        """CROWN planes (lA (N, k, n), lb (N, k), uA, ub) of each named node over the boxes.
        rows: these boxes are boxes ``rows`` of the last CROWN pass (see _reusable)."""
        N = lo.shape[0]
        x = self._bounded_input(lo, hi)
        kwargs: Dict = {}
        inter = self._reusable(lo, hi, rows, skip=set(names))
        if inter is not None:
            kwargs["intermediate_layer_bounds"] = inter
        elif self.intersect_ibp:
            try:
                _, refs = self._ibp_pass(x, None)
                kwargs["reference_bounds"] = refs
            except LirpaUnsupported:
                pass
        out = []
        for name in names:
            node = self.lirpa[name]
            k = int(torch.tensor(node.output_shape[1:]).prod())
            if name == self._input_name:   # the input itself: exact planes
                eye = torch.eye(self.n_in, dtype=self.dtype, device=self.device).expand(N, k, k)
                zero = lo.new_zeros((N, k))
                out.append((eye, zero, eye, zero))
                continue
            # an explicit identity in the node's own shape: 0.3's implicit one is flat, and
            # e.g. Concat's backward on a 3-D node then splits the wrong axis
            shape = tuple(node.output_shape[1:])
            eye_c = torch.eye(k, dtype=self.dtype, device=self.device).reshape(1, k, *shape).expand(N, k, *shape)
            with torch.no_grad():
                ret = self.lirpa.compute_bounds(
                    x=(x,), C=eye_c, method="CROWN", final_node_name=name, bound_lower=True,
                    bound_upper=True, return_A=True, needed_A_dict={name: [self._input_name]},
                    **kwargs)
            rec = ret[2][name][self._input_name]
            planes = []
            for side, bias in (("lA", "lbias"), ("uA", "ubias")):
                A = rec[side].reshape(N, k, self.n_in).detach()
                b = rec[bias]
                b = lo.new_zeros((N, k)) if b is None else b.reshape(N, k).detach()
                b = b + rules.constant_root_terms(self.lirpa, self._input_name, N, k, side=side)
                planes += [A, b]
            if any(bool(torch.isnan(t).any()) for t in planes):
                raise LirpaUnsupported(f"quad_bound: NaN in the CROWN planes of {name}")
            # the planes must reproduce CROWN's own concretised bounds: a bias term left out
            # (e.g. a constant root the record does not carry) would shift them unsoundly
            c, r = (lo + hi) / 2, (hi - lo) / 2
            for A, b, want, sgn in ((planes[0], planes[1], ret[0], -1.0), (planes[2], planes[3], ret[1], 1.0)):
                got = torch.einsum("nki,ni->nk", A, c) + b + sgn * torch.einsum("nki,ni->nk", A.abs(), r)
                want = want.reshape(N, k)
                tol = (1e-8 if self.dtype == torch.float64 else 1e-4) * (1.0 + want.abs())
                if not bool(((got - want).abs() <= tol).all()):
                    raise LirpaUnsupported(f"quad_bound: the CROWN planes of {name} do not match "
                                           f"its bounds (max gap {float((got - want).abs().max()):.3g})")
            out.append(tuple(planes))
        return out

    def quad_bound(self, lo: torch.Tensor, hi: torch.Tensor, C: torch.Tensor | None = None,
                   rows=None):
        """quad_head.QuadBound: sound lower bounds (N, m) of C @ f(x) over the boxes from
        the quadratic head (C as in bound(); computed in float64 whatever the bounder's
        dtype).  rows: optional (N,) indices saying these are boxes ``rows`` of the last
        bound() call; its intermediate bounds are then reused (checked: the boxes must be
        identical).  Raises ValueError where the model has no quadratic head."""
        head, why = self.quad_head()
        if head is None:
            raise ValueError(f"CrownBounder.quad_bound: {why}")
        from .quad_head import quad_lower
        lo, hi = self._check_box(lo, hi)
        N = lo.shape[0]
        Cm = self._check_C(C, N)
        if Cm is None:
            Cm = torch.eye(self.n_out, dtype=self.dtype, device=self.device).expand(N, self.n_out, self.n_out)
        with default_dtype(self.dtype):
            planes = self._leaf_planes(lo, hi, head.leaves, rows)
        return quad_lower(head, planes, lo, hi, Cm)

    # ---------------------------------------------------------------- public
    def ibp_bounds(self, lo: torch.Tensor, hi: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Interval bounds (lower, upper) of the raw outputs, each (N, n_out)."""
        lo, hi = self._check_box(lo, hi)
        with torch.no_grad(), default_dtype(self.dtype):
            lb, ub = self.lirpa.compute_bounds(x=(self._bounded_input(lo, hi),), method="IBP",
                                               bound_lower=True, bound_upper=True)
        return no_nan(lb), -no_nan(-ub)

    def bound(self, lo: torch.Tensor, hi: torch.Tensor, C: torch.Tensor | None = None,
              method: str = "crown", need_A: bool = False,
              alpha_iters: Optional[int] = None) -> BoundResult:
        """Sound lower bounds of C @ f(x) over the boxes [lo, hi] (see BoundResult).

        lo, hi: (N, n_in), finite, lo <= hi; C: (N, m, n_out), (m, n_out) or None (identity,
        m = n_out).  method: "ibp", "crown", "crown+ibp" (elementwise max of both),
        "crown-flip" (CROWN with every ReLU's lower slope the other one of {0, 1} than the
        adaptive choice: sound, tighter for some rows, looser for others) or "alpha-crown" (``alpha_iters`` Adam steps, default 20; falls back to CROWN when the
        graph has nothing alpha can optimise).  Every alpha-CROWN iterate is a sound bound
        (any slope in the relaxation's range gives one), and auto_LiRPA keeps each box's
        best, so the result is never below the CROWN bound it starts from (up to rounding).
        need_A: also return the CROWN plane A x + bias (not for "ibp"; for alpha-crown
        it is the last iterate's plane, which need not match ``lower``).
        Raises AlphaUnavailable where auto_LiRPA's alpha-CROWN breaks on the graph.
        A NaN bound is returned as -inf (with A = 0, bias = -inf).  Raises ValueError for bad
        arguments and LirpaUnsupported (a NotImplementedError) where some box of the batch
        reaches an undefined point (a denominator interval containing 0, log/sqrt of a value
        that may be <= 0) or an operator we refuse to bound.
        """
        if alpha_iters is not None and int(alpha_iters) < 1:
            raise ValueError(f"CrownBounder.bound: alpha_iters must be >= 1, got {alpha_iters!r}")
        with default_dtype(self.dtype):
            return self._bound(lo, hi, C, method, need_A, alpha_iters)

    def _bound(self, lo: torch.Tensor, hi: torch.Tensor, C: Optional[torch.Tensor],
               method: str, need_A: bool, alpha_iters: Optional[int] = None) -> BoundResult:
        if method not in METHODS:
            raise ValueError(f"CrownBounder.bound: method must be one of {METHODS}, got {method!r}")
        if need_A and method == "ibp":
            raise ValueError("CrownBounder.bound: need_A needs a CROWN-type method, not 'ibp'")
        lo, hi = self._check_box(lo, hi)
        N = lo.shape[0]
        Cm = self._check_C(C, N)
        if N == 0:  # auto_LiRPA cannot take an empty batch
            m = self.n_out if Cm is None else Cm.shape[1]
            e = lo.new_zeros((0, m))
            return BoundResult(lower=e, A=lo.new_zeros((0, m, self.n_in)) if need_A else None,
                               bias=e.clone() if need_A else None)
        x = self._bounded_input(lo, hi)
        if method == "ibp":
            with torch.no_grad():
                lb, _ = self.lirpa.compute_bounds(x=(x,), C=Cm, method="IBP", bound_upper=False)
            return BoundResult(lower=no_nan(lb.detach()))
        lirpa_method = "CROWN"
        if method == "alpha-crown" and self.has_optimizable:
            lirpa_method = "alpha-CROWN"
        kwargs: Dict = dict(x=(x,), C=Cm, method=lirpa_method, bound_upper=False)
        lb_ibp = None
        if self.intersect_ibp or method == "crown+ibp":
            # One cheap IBP pass (~2% of a CROWN pass) gives interval bounds of every node;
            # CROWN then keeps the tighter of its own and these for intermediate nodes.  This
            # matters where CROWN intermediates are looser than IBP (products, tanh -> 1/y).
            try:
                lb_ibp, refs = self._ibp_pass(x, Cm)
                if self.intersect_ibp:
                    kwargs["reference_bounds"] = refs
            except LirpaUnsupported:
                if method == "crown+ibp":
                    raise
        if need_A:
            kwargs.update(return_A=True,
                          needed_A_dict={self._output_name: [self._input_name]})
        if lirpa_method == "CROWN" and method == "crown-flip":
            with torch.no_grad(), self._flipped_relu_slopes():
                ret = self.lirpa.compute_bounds(**kwargs)
        elif lirpa_method == "CROWN":
            with torch.no_grad():
                ret = self.lirpa.compute_bounds(**kwargs)
        else:  # alpha-CROWN optimises with autograd
            ret = self._alpha_bounds(kwargs, alpha_iters)
        if self._head is not None and self._head[0] is not None:
            self._keep_intermediates(lo, hi)
        lb = ret[0].detach()
        A = bias = None
        if need_A:
            rec = ret[2][self._output_name][self._input_name]
            A = rec["lA"].reshape(N, lb.shape[1], self.n_in).detach()
            bias = rec["lbias"]
            bias = torch.zeros_like(lb) if bias is None else bias.reshape(N, -1).detach()
            bias = bias + rules.constant_root_terms(self.lirpa, self._input_name, N, lb.shape[1])
        if need_A:
            # A NaN anywhere in a row's plane makes it meaningless: no information there.
            bad = torch.isnan(lb) | torch.isnan(A).any(dim=2) | torch.isnan(bias)
            if bool(bad.any()):
                A = torch.where(bad.unsqueeze(2), torch.zeros_like(A), A)
                bias = torch.where(bad, torch.full_like(bias, -float("inf")), bias)
                lb = torch.where(bad, torch.full_like(lb, -float("inf")), lb)
        if method == "crown+ibp":
            lb = torch.maximum(no_nan(lb), lb_ibp)
        return BoundResult(lower=no_nan(lb), A=A, bias=bias)


# ============================================================ custom ops: Clip, Min, Max
from auto_LiRPA.operators.activation import BoundActivation  # noqa: E402
from auto_LiRPA.operators.base import Bound  # noqa: E402


class BoundClipCorwa(ClipBoundMixin, BoundActivation):
    is_const = staticmethod(_is_const)


class BoundMaxCorwa(MaxBoundMixin, Bound):
    is_const = staticmethod(_is_const)


class BoundMinCorwa(MinBoundMixin, Bound):
    is_const = staticmethod(_is_const)


def custom_ops() -> dict:
    """Custom bound classes passed to every BoundedModule (ONNX op name -> Bound class)."""
    return {"onnx::Clip": BoundClipCorwa, "onnx::Max": BoundMaxCorwa, "onnx::Min": BoundMinCorwa}
