"""Reference evaluations of the robot-team queries, for the agreement tests (issue #6).

The query modules of :mod:`corwa_crown.scenarios.robots.queries` are written with
relu tricks so that CROWN bounds them well, and the Lyapunov ones are posed over reduced
inputs.  This module evaluates the same formulas with plain numpy / torch min, max,
abs, sign and clamp (:func:`direct_formula`, :func:`push_numpy`,
:func:`agent_push_numpy`, :func:`gate_numpy`) and expands reduced Lyapunov inputs back
to full ones (:func:`full_lyapunov_inputs`), so that the tests can check that each
module computes exactly what the proof claims.  Nothing here is used for a verdict.
"""
from __future__ import annotations

import copy
from typing import Optional, Sequence

import numpy as np
import torch

from ...systems.base import Box
from .certificate import RobotCertConfig, RobotGeometry
from .queries import LyapunovQuery, RobotQuery, _Query


def agent_push_numpy(cfg: RobotCertConfig, rs: Sequence[np.ndarray], net=None) -> np.ndarray:
    """AgentPush with numpy min/abs/sign (reference for the tests): rs [(N, 2)] -> (N, 2).
    net: the learned push's phi (a torch module, evaluated in float64) when cfg.agent_learned."""
    N = rs[0].shape[0] if rs else 0
    out = np.zeros((N, 2))
    for r in rs:
        linf = np.abs(r).max(axis=1, keepdims=True)
        pyr = cfg.agent_band - linf
        if cfg.agent_learned:
            if net is None:
                raise ValueError("agent_learned: pass the push net")
            with torch.no_grad():
                phi = copy.deepcopy(net).double()(torch.as_tensor(r, dtype=torch.float64)).numpy()
            out += cfg.agent_gain * np.maximum(np.minimum(pyr, cfg.agent_slope * linf), 0.0) * np.tanh(phi)
        else:
            out -= cfg.agent_gain * np.sign(r) * np.maximum(np.minimum(pyr, cfg.agent_slope * np.abs(r)), 0.0)
    return out


def gate_numpy(cfg: RobotCertConfig, p: np.ndarray) -> np.ndarray:
    """RegionGate with numpy (N, 1); ones when there is no gate."""
    if cfg.gate is None:
        return np.ones((p.shape[0], 1))
    xl, xh, yl, yh = cfg.gate
    d = np.maximum(np.maximum(xl - p[:, 0], p[:, 0] - xh), np.maximum(yl - p[:, 1], p[:, 1] - yh))
    return np.clip(d / cfg.gate_ramp, 0.0, 1.0)[:, None]


def direct_formula(q: RobotQuery, z: torch.Tensor) -> torch.Tensor:
    """The query output evaluated from its formula with plain torch / numpy ops
    (min/max/clamp/sign, no relu tricks) — for the agreement test.  z (N, n_in) float64 -> (N, 1)."""
    m: _Query = q.module  # type: ignore[assignment]
    c, T, K = m.cfg, m.T, m.K
    dt = next(m.core.parameters()).dtype
    geom = m.core.push.geom

    def h(p):
        return m.h(p.to(dt)).to(z.dtype)

    def V(e):
        return m.V(e.to(dt)).to(z.dtype)

    def twist(p, e, rs, scale=1.0):
        N = p.shape[0]
        rr = torch.zeros(N, 2 * K, dtype=z.dtype)
        mask = torch.zeros(N, K, dtype=z.dtype)
        if not m.blind:
            for j, r in enumerate(rs):
                rr[:, 2 * j:2 * j + 2] = r
                mask[:, j] = 1.0
        feat = torch.cat([p, e, rr, mask], dim=1)
        push = torch.as_tensor(np.asarray(push_numpy(geom, c, p.numpy())), dtype=z.dtype)
        gt = torch.as_tensor(gate_numpy(c, p.numpy()), dtype=z.dtype)
        en = m.core.enc(feat.to(dt)).to(z.dtype)
        prior = -c.k_prior * e / c.v_box
        pre = gt * en + (1.0 - gt) * prior if c.gate is not None else en + prior
        slots = [] if m.blind else [r.numpy() for r in rs]
        net = getattr(m.core.agent, "net", None)
        ap = torch.as_tensor(agent_push_numpy(c, slots, net), dtype=z.dtype) if slots else 0.0
        a = torch.clamp(c.v_box * torch.tanh(pre) + ap, -c.v_box, c.v_box)
        return twist_clamp_numpy(push + scale * a, c.v_box, c.v_sum)

    k = q.k or 0
    if q.kind == "barrier":
        p = z[:, 0:2]
        if getattr(m, "agnostic", False):
            push = torch.as_tensor(push_numpy(geom, c, p.numpy()), dtype=z.dtype)
            v = twist_clamp_numpy(push + z[:, 2:4], c.v_box, c.v_sum)
            d = z[:, 4:6]
        else:
            e = z[:, 2:4]
            rs = [z[:, 4 + 2 * j:6 + 2 * j] for j in range(k)]
            d, s = z[:, 4 + 2 * k:6 + 2 * k], z[:, 6 + 2 * k:7 + 2 * k]
            v = twist(p, e, rs, s)
        out = h(p + T * (v + d)) - (1 - T * c.a_h) * h(p) - T * (c.mu_c * k * m.h_max + c.e_h)
        return torch.maximum(out, -h(p))
    if q.kind in ("lyap_leader", "lyap_follower", "lyap_reach"):
        if getattr(m, "reduced", False):   # z = (e, d[, v0]); p, r_j: pass full ones via full_lyapunov_inputs
            z = full_lyapunov_inputs(q, z)
        p, e = z[:, 0:2], z[:, 2:4]
        rs = [z[:, 4 + 2 * j:6 + 2 * j] for j in range(k)]
        d = z[:, 4 + 2 * k:6 + 2 * k]
        s0 = c.leader_scale
        if c.leader_gated and c.gate is not None:   # the gated leader: leader_scale in Q, up to 1 outside
            s0 = c.leader_scale + (1.0 - c.leader_scale) * torch.as_tensor(gate_numpy(c, p.numpy()), dtype=z.dtype)
        en = e + T * (twist(p, e, rs) + d - z[:, 6 + 2 * k:8 + 2 * k]) if q.kind == "lyap_follower" else \
            e + T * (twist(p, e, rs, s0) + d)
        if q.kind == "lyap_reach":
            return torch.maximum(V(e) - V(en) - T * c.reach_rate - T * c.e_V, c.b - V(e))
        out = (1 - T * c.a_V) * V(e) + T * c.delta - T * c.e_V - V(en)
        return torch.maximum(out, V(e) - c.b)
    if q.kind == "barrier_hmax":
        return m.h_max - h(z)
    if q.kind == "barrier_unsafe":
        # max(-h - m, outside): outside > 0 exactly off the unsafe set grown by m.grow
        pn, g = z.numpy(), m.grow
        lo, hi = geom.X_in.lo + g, geom.X_in.hi - g
        out = np.min(np.stack([pn[:, 0] - lo[0], hi[0] - pn[:, 0], pn[:, 1] - lo[1], hi[1] - pn[:, 1]], 1), 1)
        for cx, cy, r in geom.discs:
            out = np.minimum(out, (pn[:, 0] - cx) ** 2 + (pn[:, 1] - cy) ** 2 - (r + g) ** 2)
        return torch.maximum(-h(z) - c.unsafe_margin, torch.as_tensor(out, dtype=z.dtype)[:, None])
    if q.kind == "barrier_safe":
        return h(z) - c.eps0
    if q.kind == "lyap_level":
        return V(z) - c.b
    if q.kind == "lyap_goal":
        return V(z) - c.c
    if q.kind == "lyap_reach_level":
        return V(z) - c.reach_level
    raise KeyError(q.kind)


def full_lyapunov_inputs(q: RobotQuery, z: torch.Tensor, generator: Optional[torch.Generator] = None,
                         p_box: Optional[Box] = None) -> torch.Tensor:
    """For a reduced Lyapunov query (z = (e, d) or (e, w)): full inputs (p, e, r_1..r_k, d[, v0 = 0])
    with p drawn uniformly from ``p_box`` (default: the box the query was built for, else
    its centre) and each r_j uniformly from the ring |r|_inf in [lyap_min_sep, R_c] — so that
    evaluating the *full* formula there tests the reduction."""
    m: LyapunovQuery = q.module  # type: ignore[assignment]
    c, k, N = m.cfg, q.k or 0, z.shape[0]
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    box = p_box if p_box is not None else getattr(m, "p_box", None)
    if box is None:
        p = torch.tensor(m.p_ref, dtype=z.dtype).expand(N, 2)
    else:
        p = torch.as_tensor(box.lo, dtype=z.dtype) + torch.rand(N, 2, generator=g, dtype=z.dtype) * \
            torch.as_tensor(box.width, dtype=z.dtype)
    rs = []
    for _ in range(k):
        R = m.sensing_radius
        mag = c.lyap_min_sep + torch.rand(N, 1, generator=g, dtype=z.dtype) * (R - c.lyap_min_sep)
        other = (torch.rand(N, 1, generator=g, dtype=z.dtype) * 2 - 1) * mag
        sgn = torch.where(torch.rand(N, 1, generator=g, dtype=z.dtype) < 0.5, -1.0, 1.0).to(z.dtype)
        swap = torch.rand(N, 1, generator=g, dtype=z.dtype) < 0.5
        r = torch.where(swap, torch.cat([other, sgn * mag], 1), torch.cat([sgn * mag, other], 1))
        rs.append(r)
    if q.kind == "lyap_follower":   # z = (e, w): any split w = d - v0 gives the same e+
        parts = [p, z[:, 0:2]] + rs + [z[:, 2:4], torch.zeros(N, 2, dtype=z.dtype)]
    else:
        parts = [p, z[:, 0:2]] + rs + [z[:, 2:4]]
    return torch.cat(parts, dim=1)


def push_numpy(geom: RobotGeometry, cfg: RobotCertConfig, p: np.ndarray) -> np.ndarray:
    """SafetyPush evaluated with numpy (reference for the tests): radial from each disc with the
    ramp clip((rho_o^2 - |p - c|^2) / (rho_o^2 - rho_i^2), 0, 1), per axis from each wall."""
    B, G, m = cfg.push_band, cfg.push_gain, cfg.h_margin
    x, y = p[:, 0], p[:, 1]
    vx, vy = np.zeros_like(x), np.zeros_like(y)
    for cx, cy, r in geom.discs:
        dx, dy = x - cx, y - cy
        ro2, ri2 = (r + B) ** 2, (r + m) ** 2
        s = np.clip((ro2 - dx * dx - dy * dy) / (ro2 - ri2), 0.0, 1.0)
        k = G * (B - m) * s / (r + m)
        vx, vy = vx + k * dx, vy + k * dy
    lo, hi = geom.X_in.lo, geom.X_in.hi
    vx += G * (np.maximum(B - np.abs(x - lo[0]), 0) - np.maximum(B - np.abs(x - hi[0]), 0))
    vy += G * (np.maximum(B - np.abs(y - lo[1]), 0) - np.maximum(B - np.abs(y - hi[1]), 0))
    return np.stack([vx, vy], axis=1)


def twist_clamp_numpy(raw, v_box: float, v_sum: Optional[float]):
    """twist_clamp with plain ops: clip per axis, then, beyond |v_x| + |v_y| = v_sum, take half
    the excess off each magnitude (torch (N, 2) -> (N, 2))."""
    u = torch.clamp(raw, -v_box, v_box)
    if v_sum is None:
        return u
    excess = torch.clamp(u.abs().sum(dim=1, keepdim=True) - v_sum, min=0.0)
    return torch.sign(u) * torch.clamp(u.abs() - 0.5 * excess, min=0.0)
