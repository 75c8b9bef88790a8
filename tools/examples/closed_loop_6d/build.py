"""Build the 6-D closed-loop Lyapunov query: planar quadrotor, learned controller, LQR V.

    python tools/examples/closed_loop_6d/build.py --out DIR [--seed 0] [--steps 1500]

Writes to DIR:
  closed_loop.onnx      condition module (N, 6) -> (N, 1): (1 - kappa) V(s) - V(s')
  closed_loop_plain.onnx, closed_loop_difference.onnx
                        the same function written as plain V(s), V(s') or as a difference
  closed_loop_sat.onnx  the same with the controller's output scaled (a known-sat variant)
  closed_loop_net.onnx  the plain condition with a learned Lyapunov network V = |(L s, psi(s))|^2
                        (quadrotor.LyapunovNet, trained here) at kappa_net = 0.08
  closed_loop_net_lqr.onnx, closed_loop_net_nopsi.onnx
                        the ablations at the same kappa_net: the LQR V, and the learned V
                        with psi zeroed (both sat)
  roa.vnnlib            the decrease query on the sub-box minus the inner box (unsat)
  roa_small.vnnlib      the same on a sub-box half as wide (the fast test)
  beyond.vnnlib         closed_loop.onnx on the whole training box, where the clipped
                        teacher saturates and decrease fails (sat)
  weak.vnnlib           closed_loop_sat.onnx on the roa box (sat)
  roa_net.vnnlib        the roa boxes for the three closed_loop_net*.onnx files
  instances.csv, meta.json (constants, K, P, seed, imitation error), nets.pt, README.md
Run `corwa verify DIR/closed_loop.onnx DIR/roa.vnnlib` afterwards.  See quadrotor.py for
the model and what is designed / learned.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import List, Sequence, Tuple

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from quadrotor import (GRAM_SLACK, ClosedLoopCondition, Plant, gram_gap, lqr,  # noqa: E402
                       train_controller, train_lyapunov)

# Half widths of the training box, (x, z, theta, vx, vz, omega) in m, m, rad, m/s, m/s, rad/s.
TRAIN_BOX = (0.5, 0.5, 0.3, 0.5, 0.5, 1.0)
ROA_SCALE = 0.4     # the verified sub-box: 0.4 x the training box (the teacher is not clipped there)
SMALL_SCALE = 0.2   # the fast test's sub-box
INNER = 0.1         # the excluded neighbourhood of hover: INNER x the verified box
KAPPA = 0.01        # required decrease per step: V(s') <= (1 - KAPPA) V(s)
SAT_GAIN = 0.3      # the known-sat variant's controller output scale (too weak)
KAPPA_NET = 0.08    # decrease per step claimed with the learned V; the LQR V gives about 5 %
NET_MARGIN = 0.06   # training target for the decrease ratio ((1 - k) V(s) - V(s')) / V(s)
NET_STEPS = 3000    # Adam steps for the learned V

#: operator types the exported condition graph must contain (checked by build and tests)
REQUIRED_OPS = ("Sin", "Cos", "Div", "LeakyRelu", "ConstantOfShape", "Unsqueeze", "ReduceSum",
                "Gather", "Concat", "Slice", "Shape", "Reshape")


def shell_boxes(outer: Sequence[float], inner: Sequence[float]) -> List[Tuple[np.ndarray, np.ndarray]]:
    """[-outer, outer] minus the open box (-inner, inner) as 2 n disjoint boxes (lo, hi).

    Box (i, sign): |s_j| <= inner_j for j < i, s_i in sign * [inner_i, outer_i], s_j
    free in [-outer_j, outer_j] for j > i; every point of the shell is in one of them
    (the first coordinate outside the inner box decides which)."""
    outer, inner = np.asarray(outer, float), np.asarray(inner, float)
    n, out = len(outer), []
    for i in range(n):
        for sign in (1.0, -1.0):
            lo, hi = -outer.copy(), outer.copy()
            lo[:i], hi[:i] = -inner[:i], inner[:i]
            lo[i], hi[i] = (inner[i], outer[i]) if sign > 0 else (-outer[i], -inner[i])
            out.append((lo, hi))
    return out


def vnnlib_text(boxes: List[Tuple[np.ndarray, np.ndarray]], comment: str) -> str:
    """VNN-LIB: some state in one of the boxes has Y_0 <= 0 (the violation)."""
    lines = [f"; {c}" for c in comment.splitlines()] + [""]
    lines += [f"(declare-const X_{i} Real)" for i in range(6)] + ["(declare-const Y_0 Real)", ""]
    lines.append("(assert (or")
    for lo, hi in boxes:
        atoms = " ".join(f"(>= X_{i} {float(lo[i])!r}) (<= X_{i} {float(hi[i])!r})" for i in range(6))
        lines.append(f"  (and {atoms})")
    lines += ["))", "(assert (<= Y_0 0.0))", ""]
    return "\n".join(lines)


def export(module: torch.nn.Module, path: Path) -> List[str]:
    """TorchScript export with a symbolic batch; returns the graph's operator types."""
    import onnx

    import warnings

    module = module.eval()
    with warnings.catch_warnings():
        # the TorchScript exporter's deprecation notices: this graph needs its op set
        # (the dynamo exporter writes other operators), so the notice is expected
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, (torch.zeros(2, 6),), str(path), input_names=["state"],
                          output_names=["condition"], dynamic_axes={"state": {0: "batch"},
                                                                    "condition": {0: "batch"}},
                          opset_version=17, dynamo=False)
    ops = sorted({n.op_type for n in onnx.load(str(path)).graph.node})
    missing = [o for o in REQUIRED_OPS if o not in ops]
    if missing:
        raise SystemExit(f"build: {path.name} lacks operators {missing} (has {ops})")
    return ops


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    ap.add_argument("--steps", type=int, default=1500, help="Adam steps (default 1500)")
    ap.add_argument("--kappa", type=float, default=KAPPA, help=f"required decrease per step (default {KAPPA})")
    ap.add_argument("--inner", type=float, default=INNER,
                    help=f"excluded box around hover, as a fraction of the verified box (default {INNER})")
    a = ap.parse_args(argv)
    if a.steps < 1:
        ap.error(f"--steps must be >= 1, got {a.steps}")
    if not 0.0 <= a.kappa < 1.0:
        ap.error(f"--kappa must be in [0, 1), got {a.kappa}")
    if not 0.0 < a.inner < 1.0:
        ap.error(f"--inner must be in (0, 1), got {a.inner}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # deterministic and fair on a shared 2-core machine

    plant = Plant()
    k, p = lqr(plant)
    t0 = time.monotonic()
    net, rms = train_controller(plant, np.asarray(TRAIN_BOX), seed=a.seed, steps=a.steps)
    train_s = time.monotonic() - t0
    cond = ClosedLoopCondition(plant, net, p, a.kappa, form="reference")
    weak = ClosedLoopCondition(plant, net, p, a.kappa, controller_gain=SAT_GAIN, form="reference")
    ops = export(cond, out / "closed_loop.onnx")
    plain = ClosedLoopCondition(plant, net, p, a.kappa, form="plain")
    gap = gram_gap(cond, plain)
    if gap > 0:
        raise SystemExit(f"build: reference - plain has a positive eigenvalue {gap:.3g}")
    for form in ("plain", "difference"):
        export(ClosedLoopCondition(plant, net, p, a.kappa, form=form), out / f"closed_loop_{form}.onnx")
    export(weak, out / "closed_loop_sat.onnx")

    train_box = np.asarray(TRAIN_BOX)
    roa, small = train_box * ROA_SCALE, train_box * SMALL_SCALE
    t1 = time.monotonic()
    lyap, lyap_stats = train_lyapunov(plant, net, p, roa, a.inner, KAPPA_NET, seed=a.seed,
                                      steps=NET_STEPS, margin=NET_MARGIN)
    lyap_s = time.monotonic() - t1
    export(ClosedLoopCondition(plant, net, p, KAPPA_NET, form="network", lyapunov=lyap),
           out / "closed_loop_net.onnx")
    export(ClosedLoopCondition(plant, net, p, KAPPA_NET, form="plain"), out / "closed_loop_net_lqr.onnx")
    nopsi = copy.deepcopy(lyap)
    nopsi.zero_psi()
    export(ClosedLoopCondition(plant, net, p, KAPPA_NET, form="network", lyapunov=nopsi),
           out / "closed_loop_net_nopsi.onnx")
    torch.save({"controller": net.state_dict(), "P": torch.as_tensor(p), "K": torch.as_tensor(k),
                "lyapunov": lyap.state_dict()}, out / "nets.pt")
    queries = {
        "roa.vnnlib": ("closed_loop.onnx", shell_boxes(roa, roa * a.inner), "unsat",
                       f"decrease on {ROA_SCALE} x the training box minus {a.inner} x it"),
        "roa_small.vnnlib": ("closed_loop.onnx", shell_boxes(small, small * a.inner), "unsat",
                             f"decrease on {SMALL_SCALE} x the training box minus {a.inner} x it"),
        "beyond.vnnlib": ("closed_loop.onnx", shell_boxes(train_box, train_box * a.inner), "sat",
                          "decrease on the whole training box (the teacher saturates): fails"),
        "weak.vnnlib": ("closed_loop_sat.onnx", shell_boxes(roa, roa * a.inner), "sat",
                        f"controller output x {SAT_GAIN}: decrease fails on the roa box"),
    }
    rows = []
    for name, (onnx_name, boxes, expect, what) in queries.items():
        comment = (f"closed_loop_6d (planar quadrotor, tools/examples/closed_loop_6d): {what}.\n"
                   f"Y_0 = (1 - {a.kappa}) V(s) - V(s'); this file asserts Y_0 <= 0 somewhere in "
                   f"{len(boxes)} boxes.\nExpected: {expect}.")
        (out / name).write_text(vnnlib_text(boxes, comment))
        rows.append((onnx_name, name, expect))
    boxes = shell_boxes(roa, roa * a.inner)
    (out / "roa_net.vnnlib").write_text(vnnlib_text(boxes, (
        f"closed_loop_6d (planar quadrotor, tools/examples/closed_loop_6d): decrease by "
        f"{KAPPA_NET} per step on {ROA_SCALE} x the training box minus {a.inner} x it.\n"
        f"Y_0 = (1 - {KAPPA_NET}) V(s) - V(s') with V the network's own Lyapunov function "
        f"(closed_loop_net*.onnx); this file asserts Y_0 <= 0 somewhere in {len(boxes)} boxes.\n"
        "Expected: unsat for closed_loop_net.onnx (learned V), sat for closed_loop_net_lqr.onnx "
        "(LQR V) and closed_loop_net_nopsi.onnx (learned V, psi zeroed).")))
    rows += [("closed_loop_net.onnx", "roa_net.vnnlib", "unsat"),
             ("closed_loop_net_lqr.onnx", "roa_net.vnnlib", "sat"),
             ("closed_loop_net_nopsi.onnx", "roa_net.vnnlib", "sat")]
    (out / "instances.csv").write_text("".join(f"{o},{v},120\n" for o, v, _ in rows))
    meta = {"plant": asdict(plant), "K": k.tolist(), "P": p.tolist(), "kappa": a.kappa,
            "kappa_net": KAPPA_NET, "net_margin": NET_MARGIN, "net_steps": NET_STEPS,
            "net_train_s": round(lyap_s, 2), "net_sampled_min_ratio": lyap_stats["min_ratio"],
            "net_sampled_min_ratio_psi_zeroed": lyap_stats["min_ratio_psi_zeroed"],
            "train_box": list(TRAIN_BOX), "roa_scale": ROA_SCALE, "small_scale": SMALL_SCALE,
            "inner": a.inner, "sat_gain": SAT_GAIN, "seed": a.seed, "adam_steps": a.steps,
            "imitation_rms_N": rms, "reference_minus_plain_max_eig": gap, "train_s": round(train_s, 2), "onnx_ops": ops,
            "expected": {v: e for _, v, e in rows if not v.startswith("roa_net")},
            "expected_net": {o: e for o, v, e in rows if v.startswith("roa_net")}}
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    (out / "README.md").write_text(readme(meta))
    print(json.dumps({"out": str(out), "imitation_rms_N": round(rms, 5), "train_s": round(train_s, 2),
                      "onnx_ops": ops}))
    return 0


def readme(meta: dict) -> str:
    pl = meta["plant"]
    return f"""# closed_loop_6d: planar quadrotor, learned controller, LQR Lyapunov function

Written by `tools/examples/closed_loop_6d/build.py` (seed {meta['seed']}, {meta['adam_steps']}
Adam steps, imitation RMS {meta['imitation_rms_N']:.4f} N).

State s = (x, z, theta, vx, vz, omega) [m, m, rad, m/s, m/s, rad/s], deviations from hover;
inputs u = (u1, u2) [N], rotor thrusts minus m g / 2.  One forward-Euler step of
dt = {pl['dt']} s with mass {pl['mass']} kg, arm {pl['arm']} m, inertia {pl['inertia']} kg m^2,
g = {pl['g']} m/s^2:
vx' = vx - dt T sin(theta) / m, vz' = vz + dt (T cos(theta) / m - g),
omega' = omega + dt arm (u1 - u2) / inertia, positions by their velocities; T = m g + u1 + u2.

Designed: the plant, the LQR teacher u = clip(-K s, -2, 2) N of the linearised step,
V(s) = s^T P s with P the discrete Riccati matrix (a Linear layer, x*x, ReduceSum), the
controller's offset (u(0) = 0).  Learned: the 6-16-16-2 LeakyReLU controller weights
(imitating the teacher on the training box half widths {meta['train_box']}).

The network outputs Y_0 = (1 - kappa) V(s) - V(s'), kappa = {meta['kappa']}; each VNN-LIB
file asserts Y_0 <= 0 on the verified box minus a small box around hover (the decrease
of a quadratic V cannot be proven at the equilibrium itself), written as 12 disjoint boxes.

| file | network | expected |
|---|---|---|
""" + "".join(f"| {v} | {'closed_loop_sat.onnx' if v == 'weak.vnnlib' else 'closed_loop.onnx'} | {e} |\n"
              for v, e in meta["expected"].items()) + f"""
ONNX operators: {', '.join(meta['onnx_ops'])}.

Three graphs of the same condition (quadrotor.py, ClosedLoopCondition):
`closed_loop_plain.onnx` squares L s and L s' separately; `closed_loop_difference.onnx`
writes (L s - L s') . (L s + L s'); `closed_loop.onnx` (the "reference" form) splits the
step around the teacher's linear closed loop A_cl, so that only the small nonlinear
remainder e = L s' - L A_cl s enters products:
|G s|^2 - 2 (L A_cl s) . e - |e|^2 with G^T G = (1 - kappa - {GRAM_SLACK}) P - A_cl^T P A_cl.
For the stored float32 weights, reference(s) - plain(s) = s^T D s with D negative definite
(largest eigenvalue {meta['reference_minus_plain_max_eig']:.3g}, checked by build.py), so a
proof for closed_loop.onnx is one for the plain condition too.  Plain CROWN needs far
fewer boxes on the reference form; with the verifier's quadratic head bound (on by
default, `--quad-head`), which keeps the two sums of squares together, the plain graph is
the cheaper one (tools/bench_closed_loop.py):

    corwa verify closed_loop_plain.onnx roa.vnnlib

## A learned Lyapunov network

`closed_loop_net.onnx` is the plain condition with V(s) = |N(s)|^2, N(s) = (L s, psi(s)):
L a learned 6 x 6 layer (started at the LQR factor) and psi a 6-16-6 tanh net with
psi(0) = 0, trained here ({meta['net_steps']} Adam steps, {meta['net_train_s']} s) on the
hinge of the decrease ratio ((1 - k) V(s) - V(s')) / V(s) >= {meta['net_margin']} over the
roa shell, with the controller fixed, for k = kappa_net = {meta['kappa_net']}: a faster
decrease than the LQR V gives (about 5 % per step).  Sampled minimum ratio
{meta['net_sampled_min_ratio']:.4f}; with psi zeroed {meta['net_sampled_min_ratio_psi_zeroed']:.4f}.

| network (all on roa_net.vnnlib) | V | expected |
|---|---|---|
""" + "".join(f"| {o} | {d} | {meta['expected_net'][o]} |\n" for o, d in (
        ("closed_loop_net.onnx", "learned LyapunovNet"),
        ("closed_loop_net_lqr.onnx", "LQR quadratic (the ablation)"),
        ("closed_loop_net_nopsi.onnx", "learned, psi zeroed (the ablation)"))) + f"""
    corwa verify closed_loop_net.onnx roa_net.vnnlib
"""


if __name__ == "__main__":
    sys.exit(main())
