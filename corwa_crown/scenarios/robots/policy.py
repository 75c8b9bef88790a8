"""Policy networks of the omnidirectional robot team (issue #6).

Holds the torch modules that make up the shared team policy and the fixed
piecewise-linear pieces built into it: the obstacle / wall push (:class:`SafetyPush`),
the neighbour repulsion (:class:`AgentPush`), the gate onto the arrival region
(:class:`RegionGate`), the barrier prior (:class:`UnsafeDistancePrior`), the bounded
twist core with the learned encoder (:class:`TwistCore`), and the per-robot wheel-speed
policy (:class:`RobotPolicy`) with its observation features.  They live here, apart
from the certificate queries, because the simulator and the trainer run them as plain
controllers; :mod:`corwa_crown.scenarios.robots.queries` wraps the same modules into
the conditions the verifier proves (its docstring says what is and is not proven).

Everything is written with relu / min / max / clamp only (no abs, sign or where), so
that CROWN (auto_LiRPA) bounds it tightly; the ``_absd`` / ``_min`` / ``_max`` /
``_clamp`` primitives below are shared with the query modules for the same reason.
The constants and the obstacle geometry come from
:class:`corwa_crown.scenarios.robots.certificate.RobotCertConfig` and
:class:`~corwa_crown.scenarios.robots.certificate.RobotGeometry` (imported for type
hints only, so this module does not depend on the certificate package at run time).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, List, Optional, Sequence

import numpy as np
import torch
from torch import nn

from .system import RobotTeamSystem, wheels_for_twist
from ...nets.encoders import SlotLayout, make_encoder

if TYPE_CHECKING:   # annotations only: the certificate package imports this module
    from .certificate import RobotCertConfig, RobotGeometry


# -- relu-only primitives (CROWN-friendly) ---------------------------------------------
def _absd(v: torch.Tensor, c: float) -> torch.Tensor:
    """|v - c| as relu(v - c) + relu(c - v).  Written with the constant on both sides on
    purpose: auto_LiRPA 0.3 bounds relu(-(v + a)) (a Neg node) much more loosely than
    relu(-v - a) (measured: max(|x - 10|, |y + 1.5|) on a small box, CROWN lower bound
    -0.05 with the Neg form vs the exact 1.7)."""
    c = float(c)
    return torch.relu(v - c) + torch.relu(c - v)


def _min(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a - torch.relu(a - b)


def _max(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return b + torch.relu(a - b)


def _clamp(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """clip(x, lo, hi), nested so that interval bounds stay inside [lo, hi]."""
    return hi - torch.relu((hi - lo) - torch.relu(x - lo))

def twist_clamp(raw: torch.Tensor, v_box: float, v_sum: Optional[float]) -> torch.Tensor:
    """The policy's speed envelope (N, 2): |v_x|, |v_y| <= v_box and, with v_sum, also
    |v_x| + |v_y| <= v_sum (an octagon).  First u = clip(raw, +-v_box) per axis; then, if
    |u_x| + |u_y| exceeds v_sum by x, each component loses x / 2 of its magnitude:
    v_a = clip(u_a, +-m_a), m_a = min(|u_a|, (v_sum + |u_a| - |u_b|) / 2) >= (v_sum - v_box) / 2 > 0
    (the Euclidean projection onto the octagon's slanted face, symmetric in x and y).  Why an
    octagon: the wheel limit bounds the Euclidean speed (||v|| <= r u_max - L omega_max for any
    heading); a box gets only 1/sqrt(2) of it along an axis, the octagon drives along an
    axis at v_box and diagonally at v_sum / 2 per axis, with
    ||v|| <= sqrt(v_box^2 + (v_sum - v_box)^2) (:func:`twist_norm_bound`).  The map is the
    identity on the octagon."""
    ux = _clamp(raw[:, 0:1], -v_box, v_box)
    uy = _clamp(raw[:, 1:2], -v_box, v_box)
    if v_sum is None or v_sum >= 2.0 * v_box:
        return torch.cat([ux, uy], dim=1)
    ax, ay = _absd(ux, 0.0), _absd(uy, 0.0)
    mx = _min(ax, (ax - ay + v_sum) * 0.5)
    my = _min(ay, (ay - ax + v_sum) * 0.5)
    return torch.cat([_min(_max(ux, -mx), mx), _min(_max(uy, -my), my)], dim=1)


def twist_norm_bound(v_box: float, v_sum: Optional[float]) -> float:
    """max ||v|| [m/s] over the envelope of :func:`twist_clamp` (attained at a vertex)."""
    if v_sum is None or v_sum >= 2.0 * v_box:
        return float(np.sqrt(2.0) * v_box)
    return float(np.hypot(v_box, v_sum - v_box))


# -- fixed modules ----------------------------------------------------------------------------
class SafetyPush(nn.Module):
    """Push (N, 2) [m/s] away from the obstacle discs (radial) and the walls (per axis).

    Disc (c, R): push = G (band - inner) s(p) (p - c) / (R + inner), with the ramp
    s(p) = clip((rho_o^2 - |p - c|^2) / (rho_o^2 - rho_i^2), 0, 1), rho_o = R + band,
    rho_i = R + inner: zero outside the disc of radius R + band, of magnitude
    G (band - inner) on the circle R + inner (the zero level of the barrier prior), and
    along p - c everywhere, so it never reduces the Euclidean distance to the disc.  Why
    radial: the old per-face pushes on bounding squares made the paths staircases; a
    radial push is continuous and follows the round rim.  It is written with products
    and relu / clamp only (s(p) times p - c is a product of two bounded terms, which
    CROWN relaxes).  Wall of X_in: G relu(band - |distance to the wall|) inwards."""

    def __init__(self, geom: RobotGeometry, gain: float, band: float, inner: float = 0.0) -> None:
        super().__init__()
        self.geom, self.gain, self.band, self.inner = geom, float(gain), float(band), float(inner)
        if not band > inner:
            raise ValueError(f"push_band ({band}) must be larger than h_margin ({inner})")

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        x, y = p[:, 0:1], p[:, 1:2]
        B = self.band
        px = None
        py = None
        amp = self.gain * (self.band - self.inner)
        for cx, cy, r in self.geom.discs:
            ro2, ri2 = (r + B) ** 2, (r + self.inner) ** 2
            dx, dy = x - float(cx), y - float(cy)
            s = _clamp((ro2 - (dx * dx + dy * dy)) * (1.0 / (ro2 - ri2)), 0.0, 1.0)
            k = s * (amp / (r + self.inner))
            tx, ty = k * dx, k * dy
            px = tx if px is None else px + tx
            py = ty if py is None else py + ty
        lo, hi = self.geom.X_in.lo, self.geom.X_in.hi
        G = self.gain
        wx = (torch.relu(B - _absd(x, lo[0])) - torch.relu(B - _absd(x, hi[0]))) * G
        wy = (torch.relu(B - _absd(y, lo[1])) - torch.relu(B - _absd(y, hi[1]))) * G
        px = wx if px is None else px + wx
        py = wy if py is None else py + wy
        return torch.cat([px, py], dim=1)


def disc_barrier(x: torch.Tensor, y: torch.Tensor, cx: float, cy: float, rh: float) -> torch.Tensor:
    """(|p - c|^2 - rh^2) / (2 rh) (N, 1) [m]: < 0 inside the disc of radius rh, and equal
    to the Euclidean distance to its rim up to second order near the rim (hence the
    1 / (2 rh): the value is in metres there, comparable with the wall terms)."""
    dx, dy = x - float(cx), y - float(cy)
    return (dx * dx + dy * dy - rh * rh) * (0.5 / rh)


class UnsafeDistancePrior(nn.Module):
    """h prior (N, 1) [m]: min(distance to the walls of X_in - h_margin, disc_barrier of each
    obstacle disc grown by h_margin); < 0 on every disc grown by h_margin and outside X_in.
    Why a squared distance: it is smooth and convex, it needs no square root (CROWN
    bounds products well), and its one-step change is exact algebra,
    h(p + dp) = h(p) + (p - c).dp / rh + |dp|^2 / (2 rh)."""

    def __init__(self, geom: RobotGeometry, margin: float) -> None:
        super().__init__()
        self.geom, self.margin = geom, float(margin)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        x, y = p[:, 0:1], p[:, 1:2]
        lo, hi = self.geom.X_in.lo, self.geom.X_in.hi
        d = _min(_min(x - float(lo[0]), float(hi[0]) - x), _min(y - float(lo[1]), float(hi[1]) - y)) - self.margin
        for cx, cy, r in self.geom.discs:
            d = _min(d, disc_barrier(x, y, cx, cy, r + self.margin))
        return d


class AgentPush(nn.Module):
    """Repulsion (N, 2) [m/s] from the neighbours at relative positions r_j = p_j - p_i, summed
    over the slots.  Both forms are zero once |r_j|_inf >= band and at r_j = 0 (so a padded
    slot, whose r is 0, contributes nothing).

    Designed (``learned=False``): per neighbour and axis a,

        -gain * (relu(min(P_j, slope r_ja)) - relu(min(P_j, -slope r_ja))),  P_j = band - |r_j|_inf,

    i.e. away from the neighbour along each axis.

    Learned (``learned=True``, issue 16): per neighbour, a small ReLU net phi (shared by the
    slots, input r_j / band) inside a designed envelope,

        gain m_j tanh(phi(r_j / band)),   m_j = relu(min(P_j, slope |r_j|_inf)),

    so the direction and size of the push are learned and only its support and its largest
    size are designed.  Why tanh and not a clip to the envelope: a clip has zero gradient where
    it is active, and a randomly initialised net that pushes towards the neighbour at full size
    never learns out of it (measured: 300 CEGIS steps left the pair queries' worst sample at
    -0.362 to four digits); the product m_j tanh(.) is bilinear in two bounded terms, which
    CROWN relaxes.  The net starts random (its seed is the certificate's); with phi = 0 the
    push is 0 and the pair barrier queries are refuted (the learned part decides them)."""

    def __init__(self, gain: float, band: float, slope: float, learned: bool = False,
                 hidden: Sequence[int] = (16, 16)) -> None:
        super().__init__()
        self.gain, self.band, self.slope = float(gain), float(band), float(slope)
        self.learned = bool(learned) and self.gain > 0.0 and self.band > 0.0
        if self.learned:
            from ...nets.mlp import MLP
            self.net = MLP(2, 2, hidden=tuple(hidden), act="relu", centre=np.zeros(2),
                           scale=np.full(2, self.band))

    def zero_(self) -> "AgentPush":
        """Zero the learned net's last layer in place (push 0 everywhere): the ablation that shows
        the trained weights carry the pair proofs."""
        if not self.learned:
            raise ValueError("the designed push has no learned part to zero")
        last = self.net.body[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
        return self

    def forward(self, rs: Sequence[torch.Tensor]) -> Optional[torch.Tensor]:
        if not rs or self.gain == 0.0 or self.band == 0.0:
            return None
        tot = None
        for r in rs:
            rx, ry = r[:, 0:1], r[:, 1:2]
            linf = _max(_absd(rx, 0.0), _absd(ry, 0.0))
            pyr = self.band - linf
            if self.learned:
                t = torch.relu(_min(pyr, self.slope * linf)) * self.gain * torch.tanh(self.net(r))
            else:
                px = torch.relu(_min(pyr, self.slope * rx)) - torch.relu(_min(pyr, (-self.slope) * rx))
                py = torch.relu(_min(pyr, self.slope * ry)) - torch.relu(_min(pyr, (-self.slope) * ry))
                t = torch.cat([px, py], dim=1) * (-self.gain)
            tot = t if tot is None else tot + t
        return tot


class RegionGate(nn.Module):
    """gate(p) (N, 1) = clip(L-inf distance of p outside the box Q / ramp, 0, 1): exactly 0
    on Q, 1 at L-inf distance >= ramp from it."""

    def __init__(self, region: Sequence[float], ramp: float) -> None:
        super().__init__()
        self.region, self.ramp = [float(v) for v in region], float(ramp)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        x, y = p[:, 0:1], p[:, 1:2]
        xl, xh, yl, yh = self.region
        out = _max(_max(xl - x, x - xh), _max(yl - y, y - yh))
        return _clamp(out * (1.0 / self.ramp), 0.0, 1.0)


# -- the shared policy ---------------------------------------------------------------------------
class TwistCore(nn.Module):
    """feat = (p (2), e^ (2), r_1..r_K (2K), mask (K)), role scale s -> bounded world twist v (N, 2):

        a = clamp(v_box tanh(g enc(feat) - (1 - g) k_prior e^ / v_box) + agent_push(r), -v_box, v_box),
        g = gate(p)
        v = twist_clamp(push(p) + s a)     (|v_x|, |v_y| <= v_box, |v_x| + |v_y| <= v_sum)

    |a| <= v_box componentwise whatever the weights (the policy-agnostic barrier queries
    use only that); the obstacle / wall push is not scaled by s (the leader is slow in Q,
    s = leader_scale, but escapes as fast as a follower; :meth:`role_scale`)."""

    def __init__(self, geom: RobotGeometry, cfg: RobotCertConfig, n_slots: int, sensing_radius: float,
                 encoder: str = "deepsets", hidden: Sequence[int] = (32, 32), **enc_kwargs) -> None:
        super().__init__()
        self.K, self.v_box, self.encoder_name = int(n_slots), float(cfg.v_box), encoder
        self.layout = SlotLayout(self_dim=4, slot_dim=2, n_slots=self.K, ctx_dim=0)
        X = geom.X
        norm = self.layout.normalisation(self_centre=np.r_[X.centre, 0.0, 0.0],
                                         self_scale=np.r_[0.5 * X.width, cfg.e_clamp, cfg.e_clamp],
                                         slot_centre=np.zeros(2), slot_scale=np.full(2, sensing_radius))
        self.enc = make_encoder(encoder, self.layout, 2, hidden=hidden, norm=norm, **enc_kwargs)
        self.push = SafetyPush(geom, cfg.push_gain, cfg.push_band, cfg.h_margin)
        self.v_sum = None if cfg.v_sum is None else float(cfg.v_sum)
        self.leader_scale, self.leader_gated = float(cfg.leader_scale), bool(cfg.leader_gated)
        self.agent = AgentPush(cfg.agent_gain, cfg.agent_band, cfg.agent_slope, cfg.agent_learned, cfg.agent_hidden)
        self.k_prior = float(cfg.k_prior)
        self.gate = RegionGate(cfg.gate, cfg.gate_ramp) if cfg.gate is not None else None

    def learned(self, feat: torch.Tensor, use_enc: bool = True, use_agent: bool = True) -> torch.Tensor:
        """a (N, 2), |a| <= v_box: the encoder term with the formation prior and the neighbour push.

        use_enc / use_agent = False drop the gated encoder term / the neighbour push: only for
        inputs where that term is *exactly* zero (p in the gate region Q; every neighbour at
        L-inf distance >= agent_band), where the result is the same function."""
        # pre = gate enc + (1 - gate) prior = prior + gate (enc - prior): the prior inside Q,
        # the encoder alone at distance >= gate_ramp outside it
        pr = feat[:, 2:4] * (-self.k_prior / self.v_box) if self.k_prior else None
        pre = pr
        if use_enc:
            en = self.enc(feat)
            if self.gate is None:
                pre = en if pr is None else en + pr
            else:
                g = self.gate(feat[:, 0:2])
                pre = g * en if pr is None else pr + g * (en - pr)
        a = self.v_box * torch.tanh(pre) if pre is not None else feat[:, 2:4] * 0.0
        ap = self.agent([feat[:, 4 + 2 * j:6 + 2 * j] for j in range(self.K)]) if use_agent else None
        if ap is not None:
            a = _clamp(a + ap, -self.v_box, self.v_box)
        return a

    def role_scale(self, p: torch.Tensor, leader: bool):
        """s (float or (N, 1)): 1 for followers; for the leader leader_scale inside the gate region
        Q, rising with the gate to 1 at distance >= gate_ramp from Q (leader_gated), else
        leader_scale everywhere.  Why: the followers' Lyapunov queries need the leader slow only
        in Q (they bound its speed there by leader_scale v_box); outside Q a slow leader only
        slows the team (issue 16: the paper's speeds)."""
        if not leader:
            return 1.0
        if not self.leader_gated or self.gate is None:
            return self.leader_scale
        return self.leader_scale + (1.0 - self.leader_scale) * self.gate(p)

    def clamp(self, raw: torch.Tensor) -> torch.Tensor:
        """The speed envelope (:func:`twist_clamp`)."""
        return twist_clamp(raw, self.v_box, self.v_sum)

    def forward(self, feat: torch.Tensor, scale=1.0, use_enc: bool = True, use_agent: bool = True) -> torch.Tensor:
        raw = self.push(feat[:, 0:2]) + scale * self.learned(feat, use_enc, use_agent)
        return self.clamp(raw)


class RobotPolicy(nn.Module):
    """The team policy pi(y) for robot i on the system observation y = (x_i, w_i):
    wheel speeds u = W R(theta)^T (v, omega) (N, 3), with v = core(feat_i, s_i),
    omega = -omega_max tanh(k_heading wrap(theta) / omega_max).  One instance per
    robot (they share ``core``); ``blind`` drops the neighbour slots (masks 0)."""

    def __init__(self, system: RobotTeamSystem, i: int, core: TwistCore, cfg: RobotCertConfig,
                 blind: bool = False) -> None:
        super().__init__()
        self.system, self.i, self.core, self.cfg, self.blind = system, int(i), core, cfg, bool(blind)
        self.scale = cfg.leader_scale if i == 0 else 1.0   # inside Q; see TwistCore.role_scale

    def features(self, y: torch.Tensor) -> torch.Tensor:
        return robot_features(self.system, self.i, y, self.cfg, blind=self.blind)

    def twist(self, y: torch.Tensor) -> torch.Tensor:
        """World twist (N, 3) the policy asks for: (v, omega)."""
        dt = next(self.core.parameters()).dtype
        feat = self.features(y).to(dt)
        v = self.core(feat, self.core.role_scale(feat[:, 0:2], self.i == 0)).to(y.dtype)
        th = torch.atan2(torch.sin(y[:, 2]), torch.cos(y[:, 2]))
        om = -self.cfg.omega_max * torch.tanh(self.cfg.k_heading * th / self.cfg.omega_max)
        return torch.cat([v, om.unsqueeze(1)], dim=1)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return wheels_for_twist(self.system, y[:, :3], self.twist(y))


def team_wheels(policies: Sequence["RobotPolicy"], x: torch.Tensor, ws: Sequence[torch.Tensor]) -> torch.Tensor:
    """Wheel speeds (B, q, 3) of a team of RobotPolicy instances sharing one core, at joint states
    x (B, q, 3) with observations ws: the same function as calling each policy, with one core call
    for all robots (the per-robot calls were most of a 16-robot rollout's time: 61 s for 5 x 2400
    steps)."""
    pol0 = policies[0]
    core, B, q = pol0.core, x.shape[0], len(policies)
    dt = next(core.parameters()).dtype
    feats, scales, ys = [], [], []
    for i, pol in enumerate(policies):
        y = torch.cat([x[:, i], ws[i]], dim=1)
        f = pol.features(y).to(dt)
        s = core.role_scale(f[:, 0:2], pol.i == 0)
        feats.append(f)
        scales.append(s if torch.is_tensor(s) else torch.full((B, 1), float(s), dtype=dt))
        ys.append(y)
    v = core(torch.cat(feats), torch.cat(scales)).to(x.dtype).reshape(q, B, 2).transpose(0, 1)
    cfg = pol0.cfg
    th = torch.atan2(torch.sin(x[..., 2]), torch.cos(x[..., 2]))
    om = -cfg.omega_max * torch.tanh(cfg.k_heading * th / cfg.omega_max)
    return wheels_for_twist(pol0.system, x[..., :3], torch.cat([v, om.unsqueeze(-1)], dim=-1))


def reference_position(system: RobotTeamSystem, i: int, w: torch.Tensor) -> torch.Tensor:
    """Formation reference (N, 2): the target for the leader, leader + offset for followers."""
    if i == 0:
        return torch.as_tensor(system.cfg.target, dtype=w.dtype).expand(w.shape[0], 2)
    _, _, lead = system.split_obs(i, w)
    return lead + torch.as_tensor(system.cfg.formation_offsets[i - 1], dtype=w.dtype)


def robot_features(system: RobotTeamSystem, i: int, y: torch.Tensor, cfg: RobotCertConfig,
                   blind: bool = False) -> torch.Tensor:
    """feat_i = (p, clamp(p - ref_i, +-E_c), r_1..r_K, mask) (N, 4 + 3K) from y = (x_i, w_i)."""
    x, w = y[:, :3], y[:, 3:]
    slots, mask, _ = system.split_obs(i, w)
    p = x[:, :2]
    e = torch.clamp(p - reference_position(system, i, w), -cfg.e_clamp, cfg.e_clamp)
    r = (slots[:, :, :2] - p.unsqueeze(1)) * mask.unsqueeze(-1)
    if blind:
        r, mask = torch.zeros_like(r), torch.zeros_like(mask)
    return torch.cat([p, e, r.reshape(y.shape[0], -1), mask], dim=1)


def team_policies(system: RobotTeamSystem, core: TwistCore, cfg: RobotCertConfig,
                  blind: bool = False) -> List[RobotPolicy]:
    return [RobotPolicy(system, i, core, cfg, blind) for i in range(system.q)]
