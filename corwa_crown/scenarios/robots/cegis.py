"""CEGIS for the robot-team certificate (issue #6): train the shared policy, V and h
with hinge losses on the queries of :mod:`corwa_crown.scenarios.robots.queries`,
look for counterexamples (sampling + PGD from :mod:`corwa_crown.verify.attack`),
verify every query with our verifier under a per-query box budget (the wall-clock
timeouts are safety caps, reported when hit), add the verifier's counterexamples to
the buffer, repeat for a fixed number of rounds and steps.

Loss per step (all queries' outputs y must be > 0):

    L = w_imit * mean |core(feat) - v_apf|^2 / v_box^2
      + sum_q w_q * mean relu(margin - y_q(z))      (z: fresh box samples and buffered counterexamples)

v_apf is the APF nominal law's world velocity (formation gain ``k_form``, drift
compensation off) clipped to the policy's twist box, on states the APF closed
loop visits (:func:`corwa_crown.scenarios.robots.nominal.visited_states`).
Verdicts are those of :func:`corwa_crown.verify`: 'unsat' = certified.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import torch

from .certificate import RobotCertConfig, RobotCertificate
from .queries import RobotQuery, build_queries
from .policy import RegionGate, robot_features, twist_clamp
from .system import RobotTeamSystem
from .nominal import apf_velocity, visited_states
from ...certificate.query import QueryResult
from ...verify.api import VerifyConfig
from ...verify.attack import pgd_minimize
from ...verify.bab import BabConfig


@dataclass
class RobotCegisConfig:
    """One CEGIS run.  encoder: 'mlp' | 'deepsets' | 'gnn'; blind: the policy ignores
    its neighbour slots (non-cooperative baseline, with cert.mu_c = 0 set by the caller);
    rounds: train/verify rounds at most; steps: optimiser steps per round;
    agnostic_barrier: verify the barrier for every net output in the twist box
    (encoder-independent; see BarrierQuery) instead of through the trained encoder;
    train_h: also train h's residual net (off by default: h = its fixed prior);
    time_budget_s: wall-clock budget of the whole run (training stops, remaining
    queries are reported 'timeout' with 0 s when it is spent); query_timeout_s:
    per-query verifier timeout (barrier_timeout_s: for the barrier decrease queries,
    default the same); probe_samples: verifier falsification samples per box;
    train_V: also train V (off by default: inside the gate region Q, where every
    Lyapunov query lives, the policy is the fixed formation prior, and V starts as the
    quadratic the Lyapunov constants are sized for).

    Box budgets (bounded boxes per query, ``BabConfig.max_boxes``; None: unbudgeted):
    max_boxes for every query, barrier_max_boxes for the barrier decrease query and
    pair_max_boxes for the pair queries (default max_boxes).  With budgets and training
    that runs all its steps the verdicts are the same on a quiet or a busy machine; the
    timeouts and time_budget_s then only act as wall-clock safety caps (a query they
    stop says stopped_by 'wall_cap'; rounds cut short say so in ``history``)."""

    encoder: str = "deepsets"
    hidden: List[int] = field(default_factory=lambda: [32, 32])
    seed: int = 0
    blind: bool = False
    rounds: int = 2
    steps: int = 300
    batch: int = 128
    lr: float = 3e-3
    w_imit: float = 1.0
    w_query: float = 10.0
    margin: float = 0.005
    k_form: float = 3.0
    imitation_runs: int = 4
    imitation_stride: int = 10
    time_budget_s: float = 120.0
    query_timeout_s: float = 5.0
    probe_samples: int = 1 << 13
    pgd_every: int = 100
    verify: bool = True
    h_net_scale: float = 0.0
    train_h: bool = False
    agnostic_barrier: bool = True
    train_V: bool = False
    barrier_timeout_s: Optional[float] = None
    # issue #16: the inter-robot DL-VCBF queries (scenarios.robots.pair_barrier), trained with the
    # same hinge loss (margin pair_margin) and verified with the rest; never for a blind policy (it
    # has no neighbour push to keep them).  pair_agnostic (default): their form over (r, t), every
    # encoder output t, through the learned neighbour push; False: through the whole policy (7-9
    # inputs, which the verifier does not finish in the default budgets)
    pair_barrier: bool = True
    pair_agnostic: bool = True
    pair_margin: float = 0.03
    # L-inf radius [m] of slot l's r in the pair queries' *training* samples and PGD (the hinge loss);
    # they are verified on |r|_inf < rho_free, the square around the only disc pair_far leaves to the
    # policy.  0.52 is the square they were trained and verified on before pair_far took the octagon
    # (None: train on the verified boxes); training on it keeps the trained nets as they were
    pair_train_radius: Optional[float] = 0.52
    pair_timeout_s: Optional[float] = None
    max_boxes: Optional[int] = None
    barrier_max_boxes: Optional[int] = None
    pair_max_boxes: Optional[int] = None
    cert: RobotCertConfig = field(default_factory=RobotCertConfig)


@dataclass
class RobotCegisResult:
    """encoder, seed, blind, mu_c; queries: per-query verdicts of the last
    verification round; rounds: rounds run; train_seconds / verify_seconds;
    imitation_mse [(m/s)^2]; history: per round {round, loss, n_unsat, n_cex, seconds, steps,
    steps_cut_by_time_budget}; time_budget_hit: the wall-clock cap time_budget_s cut training
    short (then the trained nets, and so the verdicts, depend on machine load)."""

    encoder: str
    seed: int
    blind: bool
    mu_c: float
    queries: List[QueryResult]
    rounds: int
    train_seconds: float
    verify_seconds: float
    imitation_mse: float
    history: List[dict]
    cert: Optional[RobotCertificate] = None
    time_budget_hit: bool = False

    @property
    def n_unsat(self) -> int:
        return sum(q.verdict == "unsat" for q in self.queries)

    @property
    def all_unsat(self) -> bool:
        return bool(self.queries) and self.n_unsat == len(self.queries)

    def to_dict(self) -> dict:
        d = {k: v for k, v in dataclasses.asdict(self).items() if k != "cert"}
        d["n_unsat"], d["n_queries"], d["all_unsat"] = self.n_unsat, len(self.queries), self.all_unsat
        return d


def role_scales(cc: RobotCertConfig, p: torch.Tensor, leader: bool) -> torch.Tensor:
    """(N, 1) role scale at positions p (N, 2), the same as TwistCore.role_scale."""
    c = cc
    if not leader:
        return torch.ones(p.shape[0], 1, dtype=p.dtype)
    if not c.leader_gated or c.gate is None:
        return torch.full((p.shape[0], 1), float(c.leader_scale), dtype=p.dtype)
    with torch.no_grad():
        g = RegionGate(c.gate, c.gate_ramp)(p)
    return c.leader_scale + (1.0 - c.leader_scale) * g


def imitation_data(system: RobotTeamSystem, cfg: RobotCegisConfig):
    """(features (N, 4 + 3K), target twists (N, 2), role scales (N, 1)) for all robots on
    APF-visited states; targets are clipped to what the role can command in free space
    (s v_box per component, s the role's scale at the sample's position)."""
    nom = dataclasses.replace(system.cfg.nominal, k_form=cfg.k_form, k_target=cfg.k_form, compensate_drift=False)
    teacher = RobotTeamSystem(dataclasses.replace(system.cfg, nominal=nom))
    xs = visited_states(system, None, n_runs=cfg.imitation_runs, stride=cfg.imitation_stride, seed=cfg.seed)
    ws = system.observations(xs)
    feats, targets, scales = [], [], []
    for i in range(system.q):
        y = torch.cat([xs[:, i], ws[i]], dim=1)
        feats.append(robot_features(system, i, y, cfg.cert, blind=cfg.blind))
        v = apf_velocity(teacher, i, xs[:, i], ws[i])[:, :2]
        # the role's scale at each sample (the leader's rises outside Q: TwistCore.role_scale)
        s = role_scales(cfg.cert, xs[:, i, :2], i == 0).to(v.dtype)
        lim = s * cfg.cert.v_box
        # and to the speed envelope (the octagon), which the core's output always lies in
        targets.append(twist_clamp(torch.maximum(torch.minimum(v, lim), -lim), cfg.cert.v_box, cfg.cert.v_sum))
        scales.append(s)
    return torch.cat(feats).float(), torch.cat(targets).float(), torch.cat(scales).float()


def query_fingerprint(q: RobotQuery) -> str:
    """The one query fingerprint (corwa_crown.certificate.query) of a robot query, whose
    material is :meth:`RobotQuery.fingerprint_material`."""
    from ...certificate.query import query_fingerprint as fingerprint
    return fingerprint(q)


def _attack(q: RobotQuery, n_starts: int, seed: int) -> torch.Tensor:
    """Low points of q's output: PGD (verify.attack) from the worst of a sample, per box."""
    g = torch.Generator().manual_seed(seed)
    found = []
    mod = q.module

    def fn(x):
        return mod(x).min(dim=1).values

    for lo, hi in q.boxes[:8]:
        lo_t = torch.as_tensor(lo, dtype=torch.float32).unsqueeze(0)
        hi_t = torch.as_tensor(hi, dtype=torch.float32).unsqueeze(0)
        z = lo_t + torch.rand((8 * n_starts, lo_t.shape[1]), generator=g) * (hi_t - lo_t)
        with torch.no_grad():
            f = fn(z)
        starts = z[torch.argsort(f)[:n_starts]].unsqueeze(0)
        xb, _ = pgd_minimize(fn, lo_t, hi_t, steps=15, seed=seed, starts=starts)
        found.append(xb)
        found.append(starts[0][:4])
    return torch.cat(found).detach()


def verify_queries(queries: Sequence[RobotQuery], timeout: float, probe_samples: int = 1 << 13,
                   deadline: Optional[float] = None, cache: Optional[dict] = None,
                   barrier_timeout: Optional[float] = None,
                   pair_timeout: Optional[float] = None, max_boxes: Optional[int] = None,
                   barrier_max_boxes: Optional[int] = None,
                   pair_max_boxes: Optional[int] = None, executor=None) -> List[QueryResult]:
    """Verify each query through the one verify-queries loop (corwa_crown.certificate.query);
    past ``deadline`` (time.monotonic()) the remaining queries are reported 'timeout'
    without a run.  cache: {fingerprint: (result, timeout used)} (see verify_queries).
    max_boxes / barrier_max_boxes / pair_max_boxes: box budgets per query (see
    RobotCegisConfig); the timeouts stay wall-clock caps.
    executor (corwa_crown.verify.executor): the verifier calls fan out over its workers."""
    from ...certificate.query import verify_queries as run

    lyap = ("lyap_leader", "lyap_follower", "lyap_reach")
    vcfgs: Dict[tuple, VerifyConfig] = {}

    def by_kind(q, default, barrier, pair):
        """The barrier's or the pair queries' own setting where one is given, else the default."""
        if barrier is not None and q.kind == "barrier":
            return barrier
        if pair is not None and q.kind in ("pair_barrier", "pair_far"):
            return pair
        return default

    def budget_for(q):
        return by_kind(q, max_boxes, barrier_max_boxes, pair_max_boxes)

    def config_for(q):
        # IBP helps the min / max of the h prior; the Lyapunov queries' quadratics only need CROWN.
        # The pair queries' search frontier stays small for long (4 boxes to start), and a bound call
        # costs about the same for 50 boxes as for 2000 (auto_LiRPA's per-node overhead), so they split
        # up to 4 extra levels per call (measured, pair_n1_s0_follower: 5,009 boxes 51 s -> 20,891
        # boxes 14 s; pair_n1_s0_leader 52,735 / 75 s -> 103,756 / 32 s, one core at load 6)
        pair = q.kind in ("pair_barrier", "pair_far")
        key = ("crown" if q.kind in lyap or pair else "crown+ibp", budget_for(q), 4 if pair else 0)
        if key not in vcfgs:
            vcfgs[key] = VerifyConfig(bab=BabConfig(method=key[0], batch_size=2048, attack_every=8,
                                                    attack_samples=2048, max_boxes=key[1], max_multi_split=key[2]),
                                      probe_samples=int(probe_samples))
        return vcfgs[key]

    def timeout_for(q):
        return by_kind(q, timeout, barrier_timeout, pair_timeout)

    return run(queries, timeout, cache=cache, deadline=deadline, timeout_for=timeout_for, config_for=config_for,
               executor=executor)


def budget_kwargs(cfg: RobotCegisConfig) -> dict:
    """The box-budget keywords of :func:`verify_queries` for ``cfg``."""
    return {"max_boxes": cfg.max_boxes, "barrier_max_boxes": cfg.barrier_max_boxes,
            "pair_max_boxes": cfg.pair_max_boxes}


def robot_queries(cert: RobotCertificate, cfg: RobotCegisConfig, training: bool = False) -> List[RobotQuery]:
    """The queries a CEGIS run verifies: :func:`build_queries`, plus the pair-barrier queries when
    ``cfg.pair_barrier``.  training: the same queries with the pair queries' boxes widened to
    ``cfg.pair_train_radius`` (what the hinge loss samples; same names, same modules)."""
    qs = build_queries(cert, agnostic_barrier=cfg.agnostic_barrier)
    if cfg.pair_barrier and not cfg.blind:
        from .pair_barrier import build_pair_queries, pair_free_radius
        radius = cfg.pair_train_radius if training else None
        if radius is not None and not float(radius) >= pair_free_radius(cert):
            raise ValueError(f"RobotCegisConfig.pair_train_radius {radius} must be >= rho_free "
                             f"{pair_free_radius(cert)} m (the square the pair queries are verified on), or None")
        qs = qs + build_pair_queries(cert, agnostic=cfg.pair_agnostic, inner_radius=radius)
    return qs


def depends_on_training(q: RobotQuery, cfg: RobotCegisConfig) -> bool:
    """Does q's output depend on a parameter this run trains?"""
    return _depends_on_training(q, cfg)


def _depends_on_training(q: RobotQuery, cfg: RobotCegisConfig) -> bool:
    m = q.module
    if q.kind == "pair_far":
        return False
    if q.kind == "pair_barrier":   # through the encoder (a blind policy's encoder still sees p, e^)
        return not getattr(m, "policy_free", False)
    if q.kind in ("barrier_unsafe", "barrier_safe", "barrier_hmax"):
        return cfg.train_h
    if q.kind in ("lyap_level", "lyap_goal", "lyap_reach_level"):
        return cfg.train_V
    if q.kind == "barrier":
        return cfg.train_h or not getattr(m, "agnostic", False)
    if q.kind in ("lyap_leader", "lyap_follower", "lyap_reach"):
        return cfg.train_V or not getattr(m, "reduced", False)
    return True


def run_robots_cegis(system: RobotTeamSystem, cfg: Optional[RobotCegisConfig] = None,
                     progress=None, cache: Optional[dict] = None, executor=None) -> RobotCegisResult:
    """Train + verify within cfg.time_budget_s; returns the last round's verdicts.
    cache: shared verdicts of identical queries (see :func:`verify_queries`); executor:
    where the verifier calls run (None: this process)."""
    cfg = cfg or RobotCegisConfig()
    t_start = time.monotonic()
    deadline = t_start + cfg.time_budget_s
    torch.manual_seed(cfg.seed)
    cert = RobotCertificate(system, cfg.cert, encoder=cfg.encoder, hidden=tuple(cfg.hidden), seed=cfg.seed,
                            blind=cfg.blind, h_net_scale=cfg.h_net_scale)
    queries = robot_queries(cert, cfg)
    # queries whose output depends on a trained parameter (the others are fixed functions:
    # training cannot change them, so they get no hinge term and no PGD)
    trained = [q for q in robot_queries(cert, cfg, training=True) if _depends_on_training(q, cfg)]
    feats, targets, scales = imitation_data(system, cfg)

    def margin_of(q):
        return cfg.pair_margin if q.kind == "pair_barrier" else cfg.margin
    params = list(cert.core.parameters()) + (list(cert.V.parameters()) if cfg.train_V else [])
    if cfg.train_h:
        params += list(cert.h.net.parameters())
    params = [p for p in params if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed)
    buffer: Dict[str, torch.Tensor] = {q.name: torch.zeros(0, q.n_in) for q in queries}
    history, results = [], []
    train_s = verify_s = 0.0
    mse = float("nan")
    rounds = 0
    time_budget_hit = False
    for rnd in range(cfg.rounds):
        if time.monotonic() >= deadline:
            time_budget_hit = True
            break
        rounds += 1
        t0 = time.monotonic()
        loss_v = 0.0
        steps_done = 0
        for step in range(cfg.steps):
            if time.monotonic() >= deadline:   # the wall-clock cap: reported in history
                time_budget_hit = True
                break
            steps_done += 1
            idx = torch.randint(0, feats.shape[0], (cfg.batch,), generator=g)
            imit = torch.mean((cert.core(feats[idx], scales[idx]) - targets[idx]) ** 2) / cfg.cert.v_box ** 2
            hinge = 0.0
            for q in trained:
                z = q.sample(cfg.batch // 2, g)
                buf = buffer[q.name]
                if buf.shape[0]:
                    z = torch.cat([z, buf[torch.randint(0, buf.shape[0], (min(64, buf.shape[0]),), generator=g)]])
                hinge = hinge + torch.relu(margin_of(q) - q.module(z)).mean()
            loss = cfg.w_imit * imit + cfg.w_query * hinge
            opt.zero_grad()
            loss.backward()
            opt.step()
            loss_v = float(loss.detach())
            mse = float(imit.detach()) * cfg.cert.v_box ** 2
            if cfg.pgd_every and (step + 1) % cfg.pgd_every == 0:
                for k, q in enumerate(trained):
                    cex = _attack(q, 8, cfg.seed + step + k)
                    with torch.no_grad():
                        bad = cex[q.module(cex).min(dim=1).values < margin_of(q)]
                    buffer[q.name] = torch.cat([buffer[q.name], bad])[-512:]
            if progress is not None:
                progress(rnd, step, loss_v)
        train_s += time.monotonic() - t0
        if not cfg.verify:
            break
        t0 = time.monotonic()
        results = verify_queries(queries, cfg.query_timeout_s, cfg.probe_samples, deadline, cache=cache,
                                 barrier_timeout=cfg.barrier_timeout_s, pair_timeout=cfg.pair_timeout_s,
                                 executor=executor, **budget_kwargs(cfg))
        verify_s += time.monotonic() - t0
        n_cex = 0
        for q, r in zip(queries, results):
            if r.counterexample is not None:
                buffer[q.name] = torch.cat([buffer[q.name], torch.tensor([r.counterexample["x"]], dtype=torch.float32)])
                n_cex += 1
        history.append({"round": rnd, "loss": loss_v, "n_unsat": sum(r.verdict == "unsat" for r in results),
                        "n_cex": n_cex, "seconds": time.monotonic() - t_start, "steps": steps_done,
                        "steps_cut_by_time_budget": steps_done < cfg.steps})
        if all(r.verdict == "unsat" for r in results):
            break
    if cfg.verify and not results:
        results = [QueryResult(q.name, q.kind, "timeout", source="skipped", tags=dict(q.tags),
                               message="budget spent before verification") for q in queries]
    return RobotCegisResult(encoder=cfg.encoder, seed=cfg.seed, blind=cfg.blind, mu_c=cfg.cert.mu_c,
                            queries=results, rounds=rounds, train_seconds=train_s, verify_seconds=verify_s,
                            imitation_mse=mse, history=history, cert=cert, time_budget_hit=time_budget_hit)
