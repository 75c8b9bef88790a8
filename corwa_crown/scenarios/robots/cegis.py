"""CEGIS for the robot-team certificate (issue #6): train the shared policy, V and h
with hinge losses on the queries of :mod:`corwa_crown.scenarios.robots.queries`,
look for counterexamples (sampling + PGD from :mod:`corwa_crown.verify.attack`),
verify every query with our verifier under a per-query timeout, add the
verifier's counterexamples to the buffer, repeat within a time budget.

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

import numpy as np
import torch
from torch import nn

from .certificate import RobotCertConfig, RobotCertificate
from .queries import RobotQuery, build_queries
from ...nets.mlp import MLP
from .policy import robot_features
from .system import RobotTeamSystem
from .nominal import apf_velocity, visited_states
from ...verify.api import VerifyConfig, verify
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
    quadratic the Lyapunov constants are sized for)."""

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
    cert: RobotCertConfig = field(default_factory=RobotCertConfig)


@dataclass
class QueryResult:
    name: str
    kind: str
    k: Optional[int]
    verdict: str
    seconds: float
    certified_fraction: float
    message: str = ""
    counterexample: Optional[List[float]] = None


@dataclass
class RobotCegisResult:
    """encoder, seed, blind, mu_c; queries: per-query verdicts of the last
    verification round; rounds: rounds run; train_seconds / verify_seconds;
    imitation_mse [(m/s)^2]; history: per round {round, loss, n_unsat, n_cex}."""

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


def imitation_data(system: RobotTeamSystem, cfg: RobotCegisConfig):
    """(features (N, 4 + 3K), target twists (N, 2), role scales (N, 1)) for all robots on
    APF-visited states; targets are clipped to what the role can command in free space
    (s v_box per component)."""
    nom = dataclasses.replace(system.cfg.nominal, k_form=cfg.k_form, k_target=cfg.k_form, compensate_drift=False)
    teacher = RobotTeamSystem(dataclasses.replace(system.cfg, nominal=nom))
    xs = visited_states(system, None, n_runs=cfg.imitation_runs, stride=cfg.imitation_stride, seed=cfg.seed)
    ws = system.observations(xs)
    feats, targets, scales = [], [], []
    for i in range(system.q):
        y = torch.cat([xs[:, i], ws[i]], dim=1)
        feats.append(robot_features(system, i, y, cfg.cert, blind=cfg.blind))
        v = apf_velocity(teacher, i, xs[:, i], ws[i])[:, :2]
        s = cfg.cert.leader_scale if i == 0 else 1.0
        targets.append(torch.clamp(v, -s * cfg.cert.v_box, s * cfg.cert.v_box))
        scales.append(torch.full((v.shape[0], 1), s))
    return torch.cat(feats).float(), torch.cat(targets).float(), torch.cat(scales).float()


def query_fingerprint(q: RobotQuery) -> str:
    """A digest of everything q's output depends on: module class and flags, constants,
    the system config, input boxes and the module's parameters and buffers (the policy
    encoder's weights are left out only for modules that never evaluate it).  Two queries
    with the same digest are the same function on the same boxes, so one verdict serves both."""
    import hashlib
    m = q.module
    skip_enc = bool(getattr(m, "policy_free", False) or getattr(m, "reduced", False))
    skip_h = bool(getattr(m, "reduced", False)) or q.kind in ("lyap_level", "lyap_goal", "lyap_reach_level")
    hsh = hashlib.sha256()
    reduced = bool(getattr(m, "reduced", False))
    flags = {k: getattr(m, k, None) for k in ("agnostic", "leader", "reduced", "use_enc", "use_agent", "blind",
                                              "h_max", "level", "k", "K", "T")}
    if not reduced:
        flags["p_ref"] = getattr(m, "p_ref", None)
    # every constant of the config, also for reduced queries: a hand-picked subset would
    # let two queries that differ in a constant the subset forgot share one verdict
    consts = repr(m.cfg)
    hsh.update(repr((type(m).__name__, q.kind, q.k, flags, consts,
                     repr(m.core.push.geom.squares), repr(m.core.push.geom.X), repr(m.core.push.geom.X_in))).encode())
    for lo, hi in q.boxes:
        hsh.update(np.asarray(lo, np.float64).tobytes())
        hsh.update(np.asarray(hi, np.float64).tobytes())
    dead = _dead_prefixes(m)
    for name, t in sorted(m.state_dict().items()):
        if (skip_enc and name.startswith("core.enc.")) or (skip_h and name.startswith("h.")):
            continue
        if any(name.startswith(d) for d in dead):
            continue
        hsh.update(name.encode())
        t = t.detach().cpu().contiguous()
        if t.is_floating_point():
            t = t + 0.0   # -0.0 -> +0.0: equal values, equal bytes (a zeroed layer keeps its signs)
        hsh.update(t.numpy().tobytes())
    return hsh.hexdigest()


def _dead_prefixes(m: nn.Module) -> List[str]:
    """State-dict prefixes of the layers *before* the last Linear of every MLP whose last
    Linear weight is exactly zero: that MLP is the constant last bias whatever those layers
    hold (untrained V phi / h residual nets), so two such queries are the same function."""
    out = []
    for name, mod in m.named_modules():
        if isinstance(mod, MLP):
            lins = [i for i, layer in enumerate(mod.body) if isinstance(layer, nn.Linear)]
            last = mod.body[lins[-1]]
            finite = all(bool(torch.isfinite(p).all()) for layer in list(mod.body)[:lins[-1]]
                         for p in layer.parameters())   # 0 * inf is not 0
            if finite and bool(torch.all(last.weight == 0)):
                pre = f"{name}." if name else ""
                out += [f"{pre}body.{i}." for i in range(lins[-1])] + [f"{pre}norm."]
    return out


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
                   barrier_timeout: Optional[float] = None) -> List[QueryResult]:
    """Verify each query (verdict, seconds, certified fraction); past ``deadline``
    (time.monotonic()) the remaining queries are reported 'timeout' without a run.

    cache: {fingerprint: (result, timeout used)}; a query whose :func:`query_fingerprint` is
    in it gets that result (message says so, seconds are those of the run that produced it)
    if it was unsat / sat, or a timeout / unknown under at least the timeout it would get now."""
    # IBP helps the min / max of the h prior; the Lyapunov queries' quadratics only need CROWN
    vcfgs = {m: VerifyConfig(bab=BabConfig(method=m, batch_size=2048, attack_every=8, attack_samples=2048),
                             probe_samples=int(probe_samples)) for m in ("crown", "crown+ibp")}
    out = []
    for q in queries:
        key = query_fingerprint(q) if cache is not None else None
        tq = barrier_timeout if (barrier_timeout is not None and q.kind == "barrier") else timeout
        if key is not None and key in cache:
            r0, t0 = cache[key]
            if r0.verdict in ("unsat", "sat") or t0 >= tq:
                out.append(dataclasses.replace(r0, name=q.name, message=(r0.message + "; " if r0.message else "")
                                               + "reused: identical query verified earlier"))
                continue
        if deadline is not None and time.monotonic() >= deadline:
            out.append(QueryResult(q.name, q.kind, q.k, "timeout", 0.0, 0.0, "budget spent before this query"))
            continue
        t = min(tq, max(0.5, deadline - time.monotonic())) if deadline is not None else tq
        try:
            r = verify(q.module, q.spec(), timeout=t,
                       config=vcfgs["crown" if q.kind in ("lyap_leader", "lyap_follower", "lyap_reach") else "crown+ibp"])
            cex = r.counterexample.x.tolist() if r.counterexample is not None else None
            res = QueryResult(q.name, q.kind, q.k, r.verdict, float(r.time_s), float(r.certified_fraction),
                              r.message, cex)
        except Exception as exc:  # an adapter failure is reported, never turned into a verdict
            res = QueryResult(q.name, q.kind, q.k, "error", 0.0, 0.0, f"{type(exc).__name__}: {exc}")
        out.append(res)
        if key is not None and res.verdict != "error":
            cache[key] = (res, t)
    return out


def _depends_on_training(q: RobotQuery, cfg: RobotCegisConfig) -> bool:
    m = q.module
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
                     progress=None, cache: Optional[dict] = None) -> RobotCegisResult:
    """Train + verify within cfg.time_budget_s; returns the last round's verdicts.
    cache: shared verdicts of identical queries (see :func:`verify_queries`)."""
    cfg = cfg or RobotCegisConfig()
    t_start = time.monotonic()
    deadline = t_start + cfg.time_budget_s
    torch.manual_seed(cfg.seed)
    cert = RobotCertificate(system, cfg.cert, encoder=cfg.encoder, hidden=tuple(cfg.hidden), seed=cfg.seed,
                            blind=cfg.blind, h_net_scale=cfg.h_net_scale)
    queries = build_queries(cert, agnostic_barrier=cfg.agnostic_barrier)
    # queries whose output depends on a trained parameter (the others are fixed functions:
    # training cannot change them, so they get no hinge term and no PGD)
    trained = [q for q in queries if _depends_on_training(q, cfg)]
    feats, targets, scales = imitation_data(system, cfg)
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
    for rnd in range(cfg.rounds):
        if time.monotonic() >= deadline:
            break
        rounds += 1
        t0 = time.monotonic()
        loss_v = 0.0
        for step in range(cfg.steps):
            if time.monotonic() >= deadline:
                break
            idx = torch.randint(0, feats.shape[0], (cfg.batch,), generator=g)
            imit = torch.mean((cert.core(feats[idx], scales[idx]) - targets[idx]) ** 2) / cfg.cert.v_box ** 2
            hinge = 0.0
            for q in trained:
                z = q.sample(cfg.batch // 2, g)
                buf = buffer[q.name]
                if buf.shape[0]:
                    z = torch.cat([z, buf[torch.randint(0, buf.shape[0], (min(64, buf.shape[0]),), generator=g)]])
                hinge = hinge + torch.relu(cfg.margin - q.module(z)).mean()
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
                        bad = cex[q.module(cex).min(dim=1).values < cfg.margin]
                    buffer[q.name] = torch.cat([buffer[q.name], bad])[-512:]
            if progress is not None:
                progress(rnd, step, loss_v)
        train_s += time.monotonic() - t0
        if not cfg.verify:
            break
        t0 = time.monotonic()
        results = verify_queries(queries, cfg.query_timeout_s, cfg.probe_samples, deadline, cache=cache,
                                 barrier_timeout=cfg.barrier_timeout_s)
        verify_s += time.monotonic() - t0
        n_cex = 0
        for q, r in zip(queries, results):
            if r.counterexample is not None:
                buffer[q.name] = torch.cat([buffer[q.name], torch.tensor([r.counterexample], dtype=torch.float32)])
                n_cex += 1
        history.append({"round": rnd, "loss": loss_v, "n_unsat": sum(r.verdict == "unsat" for r in results),
                        "n_cex": n_cex, "seconds": time.monotonic() - t_start})
        if all(r.verdict == "unsat" for r in results):
            break
    if cfg.verify and not results:
        results = [QueryResult(q.name, q.kind, q.k, "timeout", 0.0, 0.0, "budget spent before verification")
                   for q in queries]
    return RobotCegisResult(encoder=cfg.encoder, seed=cfg.seed, blind=cfg.blind, mu_c=cfg.cert.mu_c,
                            queries=results, rounds=rounds, train_seconds=train_s, verify_seconds=verify_s,
                            imitation_mse=mse, history=history, cert=cert)
