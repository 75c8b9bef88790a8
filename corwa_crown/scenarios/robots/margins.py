"""How far the continuous-time robot plant is from the model the robot queries use
(issue #6; the paper's Theorem 3 and a sharper sound replacement).

The robot queries (:mod:`corwa_crown.scenarios.robots.queries`) step positions as
p+ = p + T (v + d): v the policy's world twist at the sample instant, d a free
input in the drift box D.  Two ways to carry a verdict over to the continuous
plant of :mod:`corwa_crown.scenarios.robots.continuous` (wheel speeds held over each
period):

1. **Sampled-data bound** (:func:`sampled_data_bound`; used by ``plant_model:
   sampled``, the default).  Over one period the true displacement is
   T (vbar + fbar), vbar and fbar the period means of the rotating twist
   R(omega s) v and of the drift f(s).  Every f(s) lies in the box D_K (at most K
   neighbours, each pushing with norm < k), and a box is convex, so fbar lies in
   D_K too: no margin.  ||R(phi) - I|| = 2 |sin(phi / 2)| <= |phi| gives
   ||vbar - v|| <= (1/T) int_0^T |omega| s ||v|| ds = T omega_max ||v|| / 2 =: eta
   (with ||v|| <= v_bar, below).
   Widening every drift input of the queries by eta per axis therefore makes an
   all-unsat set a statement about the continuous plant at the sample instants,
   with no Lipschitz constant of V, h or their derivatives: every constant is a
   bound from the policy's clamps.  Between samples a robot moves at most
   T (v_bar + K k) (``step_reach``; v_bar the largest ||v|| of the twist envelope,
   sqrt(v_box^2 + (v_sum - v_box)^2) for the octagon); the barrier_unsafe query is posed
   on the unsafe set grown by that much, so h >= 0 at kT keeps the whole period
   out of the obstacle discs and the walls.
2. **The paper's Theorem 3 margins** (:func:`theorem3_margins`): e^V =
   T (L_V L_x + L_Vdot) M_x / 2 + L_V eps_hat and e^h likewise, subtracted from the
   decrease conditions.  Their premise (Assumption 1 (iii)-(iv): Vdot and hdot
   Lipschitz) fails for these certificates, whose V contains eps |e|_1 and whose
   h is an L-inf distance (their gradients jump), so L_Vdot and L_hdot are
   finite-difference *estimates* at a stated radius, not constants; eps_hat is a
   grid maximum (an estimate).  The report lists every constant with its kind.

Units: m, s, rad; eta and M_x in m/s; L_x in 1/s; L_V in (units of V)/m.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Dict, List


# -- 1. the sampled-data bound ---------------------------------------------------------------
@dataclass
class SampledDataBound:
    """Sound constants of the sampled-data reading (all bounds, none estimated).

    eta: per-axis bound [m/s] on the period-mean twist's deviation from the sampled
    twist (the queries' drift inputs are widened by it; the followers' by 2 eta,
    theirs and the leader's); step_reach: bound [m] on how far a robot moves within
    one period (Euclidean, so also per axis); twist_bound: ||v|| <= this [m/s];
    drift_bound: ||f|| <= this [m/s]; assumptions: what the bound rests on."""

    eta: float
    step_reach: float
    twist_bound: float
    drift_bound: float
    omega_max: float
    dt: float
    assumptions: List[str] = field(default_factory=list)
    kind: str = "bound"

    def to_dict(self) -> dict:
        return asdict(self)


def sampled_data_bound(system, cfg) -> SampledDataBound:
    """The constants of the sampled-data reading for robot team ``system``
    (:class:`~corwa_crown.scenarios.robots.system.RobotTeamSystem`) under certificate
    constants ``cfg`` (:class:`~corwa_crown.scenarios.robots.certificate.RobotCertConfig`)."""
    T = float(system.dt)
    K, k = int(system.n_slots), float(system.cfg.interaction_gain)
    from .policy import twist_norm_bound
    v = twist_norm_bound(float(cfg.v_box), cfg.v_sum)   # max ||v|| over the policy's twist envelope
    f = K * k                                     # K terms, each of norm < k
    eta = 0.5 * T * float(cfg.omega_max) * v
    return SampledDataBound(
        eta=eta, step_reach=T * (v + f), twist_bound=v, drift_bound=f, omega_max=float(cfg.omega_max), dt=T,
        assumptions=[
            "wheel speeds computed at kT from the state at kT and held constant over [kT, (k+1)T)",
            "the policy's twist clamps hold (|v_x|, |v_y| <= v_box, |v_x| + |v_y| <= v_sum, |omega| <= "
            "omega_max), so wheel "
            "saturation and the 1 m/s speed clip never act (checked in robots_queries / tests)",
            "the interaction term f_i acts continuously; each of its at most K terms has norm < k "
            "(per-count queries n_k additionally take the neighbour selection held over the period; "
            "the n_K query covers any selection)",
        ])


# -- 2. the paper's Theorem 3 ------------------------------------------------------------------
@dataclass
class Constant:
    """One constant of Theorem 3: value, kind ("bound" or "estimate") and how it was obtained."""

    value: float
    kind: str
    how: str

    def __post_init__(self) -> None:
        if self.kind not in ("bound", "estimate"):
            raise ValueError(f"kind must be 'bound' or 'estimate', got {self.kind!r}")


@dataclass
class Theorem3Margins:
    """e^V, e^h [units of V / h per s] and the constants they are built from."""

    e_V: float
    e_h: float
    constants: Dict[str, Constant]
    sound: bool
    note: str

    def to_dict(self) -> dict:
        return {"e_V": self.e_V, "e_h": self.e_h, "sound": self.sound, "note": self.note,
                "constants": {k: asdict(c) for k, c in self.constants.items()}}


def theorem3_formula(T: float, L_x: float, M_x: float, L_f: float, L_fdot: float, eps_hat: float) -> float:
    """The paper's e_sup = T (L L_x + L_dot) M_x / 2 + L eps_hat for one function
    (V or h) with Lipschitz constant L_f and derivative constant L_fdot."""
    return 0.5 * T * (L_f * L_x + L_fdot) * M_x + L_f * eps_hat


def combine_theorem3(T: float, c: Dict[str, Constant]) -> Theorem3Margins:
    """Margins from constants named M_x, L_x, L_V, L_Vdot, L_h, L_hdot, eps_hat."""
    need = ("M_x", "L_x", "L_V", "L_Vdot", "L_h", "L_hdot", "eps_hat")
    missing = [k for k in need if k not in c]
    if missing:
        raise ValueError(f"missing Theorem 3 constants: {missing}")
    e_V = theorem3_formula(T, c["L_x"].value, c["M_x"].value, c["L_V"].value, c["L_Vdot"].value, c["eps_hat"].value)
    e_h = theorem3_formula(T, c["L_x"].value, c["M_x"].value, c["L_h"].value, c["L_hdot"].value, c["eps_hat"].value)
    est = sorted(k for k in need if c[k].kind != "bound")
    sound = not est
    note = ("every constant is a bound" if sound else
            "NOT a sound margin: " + ", ".join(est) + " are estimates (see each constant's 'how')")
    return Theorem3Margins(e_V=e_V, e_h=e_h, constants=dict(c), sound=sound, note=note)
