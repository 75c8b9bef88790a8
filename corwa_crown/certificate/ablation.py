"""Do the learned weights decide the verdicts?  The zeroed-weights ablation of a
certificate, file-based verification with onnxruntime-confirmed counterexamples, and
how far training moved each part.  Generic: any system whose nets come from
``nets.factory.build_nets`` (pi_i = BoundedPolicy, h_i = BarrierNet, V_i = LyapunovNet).

Functions:
  zero_learned_parts(nets)      copy with every (or each named) learned network part's output
                                0 (the last layers of the policy residuals, the barrier MLPs
                                and phi): pi_i = clip(prior), h_i = prior, V_i = |R z| + eps |z|
  verify_from_onnx(...)         export each query to ONNX + VNN-LIB and verify the files
                                (box budget optional); a ``sat`` is re-evaluated with
                                onnxruntime here and recorded with its outputs
  learned_magnitudes(...)       sampled maxima of |pi - pi(zeroed)|, phi, |h - h(zeroed)|
  confirmed_refutations(res)    the names whose counterexample onnxruntime reproduced
"""
from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional, Union

import numpy as np
import torch

from ..systems.base import Box


def _last_layers(nets, i: int) -> List[torch.nn.Linear]:
    """The last Linear of agent i's policy residual, barrier MLP and phi; refuses nets of
    another structure (an ablation that silently zeroes less would claim too much)."""
    out = []
    for what, mod in (("pi", nets.pi[i].net if hasattr(nets.pi[i], "net") else None),
                      ("h", nets.h[i].net if hasattr(nets.h[i], "net") else None),
                      ("V.phi", getattr(nets.V[i], "phi", None))):
        body = getattr(mod, "body", None)
        last = body[-1] if body is not None and len(body) else None
        if not isinstance(last, torch.nn.Linear):
            raise ValueError(f"agent {i + 1}: {what} has no MLP with a final Linear layer "
                             f"(zero_learned_parts needs nets built by nets.factory.build_nets)")
        out.append(last)
    return out


PARTS = ("pi", "h", "phi")


@torch.no_grad()
def zero_learned_parts(nets, parts=PARTS):
    """Deep copy of ``nets`` (CertificateNets) with the trained network parts named in
    ``parts`` (default all) switched off, i.e. their output identically 0: the last layer
    (weights and bias) of each policy residual pi_i.net ("pi"), barrier MLP h_i.net
    ("h") and V_i.phi ("phi").  The designed parts (modal rows R, Lambda, Upsilon, delta,
    the priors inside pi and h) are kept.  With an anchored policy (nets.pi_anchor) the
    residual net(y) - net(y*) is then 0 as well."""
    bad = sorted(set(parts) - set(PARTS))
    if bad:
        raise ValueError(f"unknown parts {bad}; allowed {list(PARTS)}")
    z = copy.deepcopy(nets)
    for i in range(z.q):
        for name, lin in zip(PARTS, _last_layers(z, i)):
            if name in parts:
                lin.weight.zero_()
                if lin.bias is not None:
                    lin.bias.zero_()
    return z


@torch.no_grad()
def learned_magnitudes(system, nets, n: int = 20000, seed: int = 0) -> dict:
    """Per agent (1-based keys), maxima over n uniform samples (sampled, not bounds):
    max |pi_i - pi_i(zeroed)| (= |pi_i - clip(prior)|, control units) on X_I,i x W_I,i and
    on X_i x W_i, max of phi_i summed over components (V units) on X_I,i and X_i, max
    |h_i - h_i(zeroed)| on X_i x W_i, and the largest weight of each last layer."""
    g = torch.Generator().manual_seed(seed)
    zero = zero_learned_parts(nets)
    out = {}
    for i in range(system.q):
        n_x = int(system.state_dim)
        yi = Box.product([system.initial_box(i), system.initial_observation_box(i)]).sample(n, g)
        yo = Box.product([system.operating_box(i), system.observation_box(i)]).sample(n, g)

        def phi(y):
            x, w = y[:, :n_x], y[:, n_x:]
            return (nets.V_value(i, x, w) - zero.V_value(i, x, w)).sum(dim=1).max()

        pi_last, h_last, phi_last = _last_layers(nets, i)
        out[str(i + 1)] = {
            "max_abs_pi_minus_nominal_on_initial": float((nets.pi[i](yi) - zero.pi[i](yi)).abs().max()),
            "max_abs_pi_minus_nominal_on_operating": float((nets.pi[i](yo) - zero.pi[i](yo)).abs().max()),
            "max_phi_on_initial": float(phi(yi)),
            "max_phi_on_operating": float(phi(yo)),
            "max_abs_h_net_on_operating": float((nets.h[i](yo) - zero.h[i](yo)).abs().max()),
            "last_layer_max_abs": {"pi": float(pi_last.weight.abs().max()), "phi": float(phi_last.weight.abs().max()),
                                   "h": float(h_last.weight.abs().max())},
            "sampled": True,
        }
    return out


def verify_from_onnx(system, nets, cert_cfg, out: Union[str, Path], timeout: float,
                     names: Optional[Iterable[str]] = None, log: Optional[Callable[[str], None]] = None,
                     max_boxes: Optional[int] = None, bab: Optional[dict] = None) -> Dict[str, dict]:
    """Export every (or each named) frozen query of (system, nets) to out/onnx, out/vnnlib
    and verify the files (``verify(path, spec)``: a ``sat`` needs onnxruntime to
    reproduce the violation).  ``max_boxes`` (per query) makes the verdicts independent
    of machine load; ``timeout`` [s] is then a wall-clock safety cap (``stopped_by``
    "wall_cap" when hit).  ``bab``: further BabConfig fields.  Each counterexample is
    evaluated once more with onnxruntime here and recorded with its outputs.  Returns
    name -> {verdict, seconds, boxes, certified_fraction, stopped_by, counterexample:
    {x, inputs, y_onnxruntime, confirmed, checked_by} or None, onnx, vnnlib}."""
    from ..spec.onnx_export import export_onnx
    from ..spec.ort import run_onnx
    from ..spec.vnnlib import write_vnnlib
    from ..verify.api import VerifyConfig, verify
    from ..verify.bab import BabConfig
    from .conditions import build_conditions, condition_spec

    log = log or (lambda s: None)
    out = Path(out)
    (out / "onnx").mkdir(parents=True, exist_ok=True)
    (out / "vnnlib").mkdir(parents=True, exist_ok=True)
    vcfg = VerifyConfig(bab=BabConfig(**{**(bab or {}), "max_boxes": max_boxes}), threads=1)
    wanted = None if names is None else set(names)
    res: Dict[str, dict] = {}
    for c in build_conditions(system, nets, cert_cfg, live=False):
        if wanted is not None and c.name not in wanted:
            continue
        onnx_p, vnn_p = out / "onnx" / f"{c.name}.onnx", out / "vnnlib" / f"{c.name}.vnnlib"
        export_onnx(c.module, c.n_in, onnx_p)
        spec = condition_spec(c)
        write_vnnlib(spec, vnn_p, comment=f"{c.name}: holds iff every output > 0")
        t0 = time.monotonic()
        r = verify(str(onnx_p), spec, timeout=timeout, config=vcfg)
        entry = {"verdict": r.verdict, "seconds": time.monotonic() - t0, "boxes": int(r.boxes),
                 "certified_fraction": float(r.certified_fraction), "stopped_by": r.stopped_by,
                 "counterexample": None, "onnx": str(onnx_p), "vnnlib": str(vnn_p)}
        if r.counterexamples:
            x = np.asarray(r.counterexamples[0].x, dtype=np.float64)
            y = run_onnx(str(onnx_p), x[None, :].astype(np.float32))[0]
            entry["counterexample"] = {"x": x.tolist(), "inputs": list(c.input_names),
                                       "y_onnxruntime": np.asarray(y, dtype=np.float64).tolist(),
                                       "confirmed": bool(np.min(y) <= 0.0), "checked_by": r.counterexamples[0].checked_by}
        res[c.name] = entry
        log(f"{c.name}: {r.verdict} ({entry['seconds']:.1f} s, {entry['boxes']} boxes)")
    return res


def confirmed_refutations(res: Dict[str, dict]) -> List[str]:
    """Sorted names of ``verify_from_onnx`` results that are ``sat`` with a counterexample
    whose onnxruntime output violates the property (some output <= 0)."""
    return sorted(k for k, v in res.items()
                  if v["verdict"] == "sat" and v["counterexample"] and v["counterexample"]["confirmed"])
