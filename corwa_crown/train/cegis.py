"""Counterexample-guided training and verification (CEGIS) of a certificate.

One round:
 1. train (<= ``epochs`` passes over the uniform samples, plus a batch of the
    counterexample buffer per step) on the conditions of non-frozen agents;
 2. for every condition without a still-valid proof (cheap queries first):
    falsify by sampling + PGD on the frozen module; if that finds y <= 0, the
    worst points go to the buffer; otherwise run the verifier under the
    per-query timeout; its counterexamples go to the buffer too;
 3. freeze agents whose conditions (and whose neighbours) are all proven
    (``freeze_certified``), save a checkpoint.
Stops when every condition is ``unsat`` or the round / time budget ends.
Proofs are cached by :func:`agents.condition_fingerprint`, so a proof is only
reused for exactly the function it was made for.  Re-running with the same
``out`` directory resumes from the last checkpoint.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
import torch

from ..certificate.conditions import CertificateConfig, Condition, build_conditions
from ..nets.factory import local_box
from .agents import AgentFreezer, condition_fingerprint, depends_on
from .config import TrainConfig
from .data import ConditionData, CounterexampleBuffer
from .losses import total_loss
from ..certificate.query import QueryResult, verify_query

CHECKPOINT_DIR = "checkpoints"


# one record for every query of every scenario (corwa_crown.certificate.query); source here:
# 'attack' (falsified by our own sampling / PGD, no verifier call), 'verify', 'cached'
# (an earlier proof of the identical function) or 'skipped'
QueryRecord = QueryResult


def _record(c, verdict: str, seconds: float, boxes: int, frac: float, rnd: int, source: str, fp: str,
            ncex: int = 0, message: str = "") -> QueryResult:
    return QueryResult(c.name, c.kind, verdict, float(seconds), float(frac), int(boxes), c.agent, message, source, fp,
                       n_counterexamples=int(ncex), round=int(rnd))


def _cached_proof(c, proof: QueryResult) -> QueryResult:
    """The record of ``c`` whose verdict is an earlier proof of the identical function
    (its own from an earlier round, or a twin's: then ``reused_from`` names the twin)."""
    rec = QueryRecord(**{**asdict(proof), "source": "cached"})
    if proof.name != c.name:
        rec.name, rec.kind, rec.agent, rec.reused_from = c.name, c.kind, c.agent, proof.name
    return rec


@dataclass
class CegisResult:
    records: Dict[str, QueryRecord]
    rounds: int
    all_unsat: bool
    history: List[dict] = field(default_factory=list)
    train_seconds: float = 0.0
    verify_seconds: float = 0.0
    seconds: float = 0.0
    resumed_from: Optional[int] = None


def query_cost(cond: Condition) -> tuple:
    """Sort key: few inputs and few boxes first (cheap proofs / quick falsification)."""
    return (cond.n_in, len(cond.boxes), cond.n_out, cond.agent)


def attack(cond: Condition, cfg: TrainConfig, seed: int = 0, threshold: float = 0.0) -> torch.Tensor:
    """Points (k, n_in) where the frozen condition fails (min output <= threshold; 0:
    a real violation), the worst first (at most cfg.cex_per_query); empty if none found."""
    from ..verify.attack import pgd_minimize

    g = torch.Generator().manual_seed(seed)

    def fn(x: torch.Tensor) -> torch.Tensor:
        return cond.module(x).min(dim=1).values - threshold

    los, his, starts, bad_x, bad_f = [], [], [], [], []
    R = int(cfg.attack_restarts)
    for lo, hi in cond.boxes:
        lo_t = torch.as_tensor(lo, dtype=torch.float32)
        hi_t = torch.as_tensor(hi, dtype=torch.float32)
        x = lo_t + torch.rand((cfg.attack_samples, lo_t.numel()), generator=g) * (hi_t - lo_t)
        with torch.no_grad():
            f = fn(x)
        idx = torch.topk(f, min(R, f.numel()), largest=False).indices
        starts.append(x[idx])
        bad = f <= 0
        bad_x.append(x[bad])
        bad_f.append(f[bad])
        los.append(lo_t)
        his.append(hi_t)
    lo_b, hi_b = torch.stack(los), torch.stack(his)
    st = torch.stack([s if s.shape[0] == R else s[torch.arange(R) % s.shape[0]] for s in starts])
    xs, fs = pgd_minimize(fn, lo_b, hi_b, steps=cfg.attack_steps, restarts=R, seed=seed, starts=st)
    keep = fs <= 0
    bad_x.append(xs[keep].detach())
    bad_f.append(fs[keep].detach())
    X, F = torch.cat(bad_x), torch.cat(bad_f)
    if X.shape[0] == 0:
        return X
    order = torch.argsort(F)[: max(1, cfg.cex_per_query)]
    return X[order]


class Cegis:
    """The loop for one (system, nets, certificate config, train config).

    out: directory for checkpoints (None: no checkpoints, no resume).
    executor: the verifier calls of every pass fan out over its workers (see
    :meth:`_verify_fanned_out`: the same verdicts, boxes, buffer and nets as in-process)."""

    def __init__(self, system, nets, cert: CertificateConfig, cfg: TrainConfig,
                 out: Optional[Path] = None, verify_config=None,
                 log: Optional[Callable[[str], None]] = None, executor=None) -> None:
        self.system, self.nets, self.cert, self.cfg = system, nets, cert, cfg
        # corwa_crown.verify.executor: where the verifier calls run (None: this process);
        # the caller owns it (opens and closes it)
        self.executor = executor
        self.out = Path(out) if out is not None else None
        if verify_config is None and cfg.bab:
            from ..verify.api import VerifyConfig
            from ..verify.bab import BabConfig
            verify_config = VerifyConfig(bab=BabConfig(**cfg.bab))
        self.verify_config = verify_config
        self.log = log or (lambda s: None)
        # set by the caller (certify: a hash of the whole run config); a checkpoint
        # written under another fingerprint is refused instead of silently resumed
        self.fingerprint: Optional[str] = None
        torch.manual_seed(cfg.seed)
        self.live = build_conditions(system, nets, cert, live=True)
        self.data = ConditionData(self.live, cfg.n_samples, cfg.val_fraction, cfg.seed)
        self.buffer = CounterexampleBuffer(cfg.cex_variants, cfg.cex_sigma, cfg.buffer_cap, cfg.seed + 1)
        self.freezer = AgentFreezer(nets)
        if not cfg.train_policy:
            # certify a given controller: only V, h and the couplings are trained
            for p in nets.pi.parameters():
                p.requires_grad_(False)
        if cfg.fixed_parameters:
            import fnmatch
            for name, p in nets.named_parameters():
                if any(fnmatch.fnmatchcase(name, pat) for pat in cfg.fixed_parameters):
                    p.requires_grad_(False)
        self.params = [p for p in nets.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr)
        self.round = 0
        self.records: Dict[str, QueryRecord] = {}
        self.proofs: Dict[str, QueryRecord] = {}   # fingerprint -> unsat record
        self.wall_caps: List[str] = []               # queries a wall-clock cap (not a budget) stopped
        self.history: List[dict] = []
        self.train_seconds = 0.0
        self.verify_seconds = 0.0
        self.gen = torch.Generator().manual_seed(cfg.seed + 2)
        self.resumed_from: Optional[int] = None
        self._in_round_zero = False

    # -- checkpoints -------------------------------------------------------------
    def checkpoint_path(self) -> Optional[Path]:
        return None if self.out is None else self.out / CHECKPOINT_DIR / "last.pt"

    def save(self) -> None:
        if self.out is None:
            return
        d = self.out / CHECKPOINT_DIR
        d.mkdir(parents=True, exist_ok=True)
        state = {"round": self.round, "nets": self.nets.state_dict(), "optimizer": self.opt.state_dict(),
                 "buffer": self.buffer.state_dict(), "freezer": self.freezer.state_dict(),
                 "records": {k: asdict(v) for k, v in self.records.items()},
                 "proofs": {k: asdict(v) for k, v in self.proofs.items()}, "history": self.history,
                 "train_seconds": self.train_seconds, "verify_seconds": self.verify_seconds,
                 "generator": self.gen.get_state(), "fingerprint": self.fingerprint}
        tmp = d / f"round_{self.round:03d}.pt"
        torch.save(state, tmp)
        # last.pt written via a temporary name so a crash never leaves it torn
        part = d / "last.pt.part"
        torch.save(state, part)
        part.replace(d / "last.pt")

    def try_resume(self) -> bool:
        p = self.checkpoint_path()
        if p is None or not p.is_file():
            return False
        state = torch.load(p, weights_only=False)
        old = state.get("fingerprint")
        if self.fingerprint is not None and old != self.fingerprint:
            raise ValueError(f"{p}: checkpoint was written by a run with a different configuration "
                             f"(fingerprint {old} != {self.fingerprint}); use a new output folder or "
                             f"delete {p.parent} to start afresh")
        try:
            self.nets.load_state_dict(state["nets"])
        except RuntimeError as e:
            first = str(e).strip().splitlines()[-1].strip()
            raise ValueError(f"{p}: checkpoint does not match the current networks ({first}); use a new "
                             f"output folder or delete {p.parent} to start afresh") from None
        self.opt.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.freezer.load_state_dict(state["freezer"])
        self.records = {k: QueryRecord(**v) for k, v in state["records"].items()}
        self.proofs = {k: QueryRecord(**v) for k, v in state["proofs"].items()}
        self.history = list(state["history"])
        self.train_seconds = float(state["train_seconds"])
        self.verify_seconds = float(state["verify_seconds"])
        self.gen.set_state(state["generator"])
        self.round = int(state["round"])
        self.resumed_from = self.round
        self.log(f"resumed from {p} (round {self.round})")
        return True

    # -- training ----------------------------------------------------------------
    def _violations(self, conds: List[Condition]) -> int:
        """Validation + buffer points with y < margin / 2 (early-stop test)."""
        n = 0
        with torch.no_grad():
            for c in conds:
                m = 0.5 * self.cfg.loss.margin(c.kind)
                for z in (self.data.val.get(c.name), self.buffer.get(c.name)):
                    if z is not None and z.shape[0]:
                        n += int((c(z).min(dim=1).values < m).sum())
        return n

    def train_round(self) -> dict:
        cfg = self.cfg
        conds = self.freezer.trainable_conditions(self.live, self.system)
        lr = cfg.lr * cfg.lr_decay ** self.round
        for gparam in self.opt.param_groups:
            gparam["lr"] = lr
        info = {"epochs": 0, "lr": lr, "loss": None, "val_violations": None}
        if not conds:
            return info
        agents = sorted({c.agent for c in conds})
        boxes = {i: local_box(self.system, i) for i in agents}
        n = min(int(self.data.train[c.name].shape[0]) for c in conds)
        B = min(cfg.batch_size, n)
        steps = max(1, n // B)
        bar = _bar(range(cfg.epochs), cfg.progress, f"round {self.round + 1} train")
        for ep in bar:
            perms = {c.name: torch.randperm(int(self.data.train[c.name].shape[0]), generator=self.gen)
                     for c in conds}
            tot = 0.0
            for s in range(steps):
                batches = {c.name: self.data.train[c.name][perms[c.name][s * B:(s + 1) * B]] for c in conds}
                cex = {}
                for c in conds:
                    pts = self.buffer.get(c.name)
                    if pts is not None and pts.shape[0]:
                        k = torch.randint(0, pts.shape[0], (min(cfg.buffer_batch, pts.shape[0]),),
                                          generator=self.gen)
                        cex[c.name] = pts[k]
                ctrl = {i: boxes[i].sample(B, self.gen) for i in agents}
                loss, parts = total_loss(conds, batches, cfg.loss, cex, self.system, self.nets, ctrl)
                self.opt.zero_grad()
                if loss.requires_grad:
                    loss.backward()
                    self.opt.step()
                self.freezer.restore()
                tot += parts["total"]
            info["epochs"] = ep + 1
            info["loss"] = tot / steps
            if cfg.early_stop or ep == cfg.epochs - 1:
                nv = self._violations(conds)
                info["val_violations"] = nv
                if hasattr(bar, "set_postfix"):
                    bar.set_postfix(loss=f"{info['loss']:.4g}", viol=nv)
                if cfg.early_stop and nv == 0:
                    break
        if hasattr(bar, "close"):
            bar.close()
        return info

    # -- verification ----------------------------------------------------------------
    def verify_condition(self, cond: Condition, timeout: float, allow_attack: bool = True) -> QueryRecord:
        """Verdict for one frozen condition (cached proof, own attack, or verifier)."""
        fp = condition_fingerprint(cond, self.system)
        if fp in self.proofs:
            r = self.proofs[fp]
            return _cached_proof(cond, r)
        t0 = time.monotonic()
        if allow_attack:
            bad = attack(cond, self.cfg, seed=self.cfg.seed + self.round)
            if bad.shape[0]:
                self.buffer.add(cond, bad)
                return _record(cond, "sat", time.monotonic() - t0, 0, 0.0, self.round, "attack", fp,
                               int(bad.shape[0]), "falsified by sampling/PGD")
        rec, res = verify_query(cond, max(1.0, timeout), self._verify_config(final=not allow_attack), fp)
        return self._take_result(cond, fp, rec, res)

    def _verify_config(self, final: bool):
        """The verifier settings with this pass's box budget (train.verify_max_boxes in
        the rounds, final_max_boxes in the final pass; None leaves the search unbudgeted)."""
        import dataclasses

        from ..verify.api import VerifyConfig

        base = self.verify_config if self.verify_config is not None else VerifyConfig(threads=1)
        budget = self.cfg.final_max_boxes if final else self.cfg.verify_max_boxes
        if budget is None:
            return self.verify_config
        return dataclasses.replace(base, bab=dataclasses.replace(base.bab, max_boxes=int(budget)))

    def verify_all(self, timeout: float, deadline: Optional[float] = None,
                   allow_attack: bool = True) -> Dict[str, QueryRecord]:
        """Verdicts for every frozen condition.  With allow_attack (the CEGIS
        rounds), all conditions are attacked first and the verifier only runs for
        agents none of whose conditions was falsified (the others will change in
        the next round anyway: a proof now would be wasted); their remaining
        queries are recorded as 'deferred'.  allow_attack=False (final pass):
        verify() on everything without a proof of the identical function."""
        frozen = build_conditions(self.system, self.nets, self.cert, live=False)
        out: Dict[str, QueryRecord] = {}
        t0 = time.monotonic()
        order = sorted(frozen, key=query_cost)
        failing_agents = set()
        if allow_attack and self.cfg.lazy_verify:
            for c in order:
                fp = condition_fingerprint(c, self.system)
                if fp in self.proofs:
                    continue
                t1 = time.monotonic()
                bad = attack(c, self.cfg, seed=self.cfg.seed + self.round)
                if not bad.shape[0] and self.cfg.near_margin > 0:
                    # no violation, but points closer to it than a fraction of the training
                    # margin: the verifier needs that room, so they go to the buffer (the
                    # verdict is still decided by the verifier below)
                    near = attack(c, self.cfg, seed=self.cfg.seed + self.round,
                                  threshold=self.cfg.near_margin * self.cfg.loss.margin(c.kind))
                    if near.shape[0]:
                        self.buffer.add(c, near)
                if bad.shape[0]:
                    self.buffer.add(c, bad)
                    failing_agents.add(c.agent)
                    out[c.name] = _record(c, "sat", time.monotonic() - t1, 0, 0.0, self.round, "attack", fp,
                                          int(bad.shape[0]), "falsified by sampling/PGD")
        label = "final" if not allow_attack else f"round {self.round + (0 if self._in_round_zero else 1)}"
        if self.executor is not None:
            self._verify_fanned_out(order, out, failing_agents, timeout, deadline, allow_attack, label)
            order = [c.name for c in frozen]
            self.verify_seconds += time.monotonic() - t0
            return {k: out[k] for k in order}
        for c in _bar(order, self.cfg.progress, f"{label} verify"):
            if c.name in out:
                continue
            fp = condition_fingerprint(c, self.system)
            if fp not in self.proofs and set(depends_on(self.system, c.agent)) & failing_agents:
                out[c.name] = _record(c, "deferred", 0.0, 0, 0.0, self.round, "skipped", fp, 0,
                                      "not verified: a query of this agent or one it reads was falsified")
                continue
            left = timeout if deadline is None else min(timeout, deadline - time.monotonic())
            if left <= 0 and fp not in self.proofs:
                out[c.name] = _record(c, "timeout", 0.0, 0, 0.0, self.round, "skipped", fp, 0,
                                      "wall-clock safety cap: time budget exhausted before this query")
                self.wall_caps.append(c.name)
                continue
            out[c.name] = self.verify_condition(c, left, allow_attack and not self.cfg.lazy_verify)
        self.verify_seconds += time.monotonic() - t0
        order = [c.name for c in frozen]
        return {k: out[k] for k in order}

    def _verify_fanned_out(self, order: List[Condition], out: Dict[str, QueryRecord], failing_agents: set,
                           timeout: float, deadline: Optional[float], allow_attack: bool, label: str) -> None:
        """The serial loop of :meth:`verify_all` with its verifier calls on ``self.executor``.

        The serial loop's outcome depends on nothing but the frozen modules, the box
        budget and (through the buffer's generator) the order of buffer additions, so:
        (1) the verifier calls it could make (conditions without a proof, not deferred;
        with allow_attack and not lazy_verify, those the driver's own attack left
        standing) run as jobs, one per distinct fingerprint; (2) a later twin of a query
        that came back unproven runs as a second wave (the serial loop re-verifies it);
        (3) the serial loop is replayed in order on these results: deferrals, proofs of
        twins ('cached'), buffer additions, wall caps.  Only the wall-clock parts differ:
        a job's timeout counts from its start, and past the deadline no job starts (those
        conditions get the serial loop's 'skipped' timeout)."""
        from ..certificate.query import fan_out

        attack_first = allow_attack and not self.cfg.lazy_verify
        vcfg = self._verify_config(final=not allow_attack)
        known = set(self.proofs)
        fps = {c.name: condition_fingerprint(c, self.system) for c in order}
        # conditions the serial loop may hand to the verifier (a twin proven earlier in the
        # pass would be 'cached' instead: decided in the replay)
        cand = [c for c in order if c.name not in out and fps[c.name] not in known
                and not set(depends_on(self.system, c.agent)) & failing_agents]
        attacked: Dict[str, tuple] = {}   # name -> (violating points, seconds)
        if attack_first:
            for c in cand:   # the same points as the serial loop's attack: same seed, same module
                t1 = time.monotonic()
                bad = attack(c, self.cfg, seed=self.cfg.seed + self.round)
                attacked[c.name] = (bad, time.monotonic() - t1)
        runs = [c for c in cand if not (c.name in attacked and attacked[c.name][0].shape[0])]
        got: Dict[str, tuple] = {}   # name -> (record, VerifyResult or None)

        def wave(conds: List[Condition]) -> None:
            def timeout_now(k: int) -> Optional[float]:
                left = timeout if deadline is None else min(timeout, deadline - time.monotonic())
                return None if left <= 0 else max(1.0, left)   # the serial loop's timeout

            it = fan_out(self.executor, conds, timeout_now, lambda k: vcfg, [fps[c.name] for c in conds])
            for k, rec, raw, _t in _bar(it, self.cfg.progress, f"{label} verify"):
                got[conds[k].name] = (rec, raw)

        firsts: Dict[str, Condition] = {}
        for c in runs:
            firsts.setdefault(fps[c.name], c)
        wave(list(firsts.values()))
        again = [c for c in runs if firsts[fps[c.name]] is not c
                 and firsts[fps[c.name]].name in got and got[firsts[fps[c.name]].name][0].verdict != "unsat"]
        if again:
            wave(again)
        for c in order:   # the serial loop, on these results
            if c.name in out:
                continue
            fp = fps[c.name]
            if fp not in self.proofs and set(depends_on(self.system, c.agent)) & failing_agents:
                out[c.name] = _record(c, "deferred", 0.0, 0, 0.0, self.round, "skipped", fp, 0,
                                      "not verified: a query of this agent or one it reads was falsified")
            elif fp in self.proofs:
                out[c.name] = _cached_proof(c, self.proofs[fp])
            elif c.name in attacked and attacked[c.name][0].shape[0]:
                bad, secs = attacked[c.name]
                self.buffer.add(c, bad)
                out[c.name] = _record(c, "sat", secs, 0, 0.0, self.round, "attack", fp, int(bad.shape[0]),
                                      "falsified by sampling/PGD")
            elif c.name not in got:   # no job started for it: the deadline had passed
                out[c.name] = _record(c, "timeout", 0.0, 0, 0.0, self.round, "skipped", fp, 0,
                                      "wall-clock safety cap: time budget exhausted before this query")
                self.wall_caps.append(c.name)
            else:
                out[c.name] = self._take_result(c, fp, *got[c.name])

    def _take_result(self, cond: Condition, fp: str, rec: QueryRecord, res) -> QueryRecord:
        """verify_condition's bookkeeping of one verifier result (wall caps, buffer, proofs)."""
        if getattr(res, "stopped_by", None) == "wall_cap":
            self.wall_caps.append(cond.name)
        rec.round = self.round
        if res is not None and res.counterexamples:
            xs = torch.as_tensor(np.stack([np.asarray(c.x, dtype=np.float64) for c in res.counterexamples]),
                                 dtype=torch.float32)
            self.buffer.add(cond, xs[: max(1, self.cfg.cex_per_query)])
        if rec.verdict == "unsat":
            self.proofs[fp] = rec
        return rec

    def update_freeze(self) -> None:
        if not self.cfg.freeze_certified:
            return
        changed = True
        while changed:
            changed = False
            for i in range(self.system.q):
                if i in self.freezer.frozen:
                    continue
                mine = [r for r in self.records.values() if r.agent == i]
                nbrs = [nb.index for nb in self.system.neighbours(i) if not nb.exogenous]
                if mine and all(r.verdict == "unsat" for r in mine) and all(j in self.freezer.frozen for j in nbrs):
                    self.freezer.freeze(i)
                    self.log(f"agent {i + 1} certified: frozen")
                    changed = True

    def _round_zero(self, deadline: float) -> bool:
        """verify_first: verdicts of the untrained certificate; True if all unsat."""
        t0 = time.monotonic()
        self._in_round_zero = True
        try:
            self.records = self.verify_all(self.cfg.verify_timeout, deadline)
        finally:
            self._in_round_zero = False
        self.update_freeze()
        self.history.append(_round_zero_entry(self.records, time.monotonic() - t0))
        self.history[-1]["frozen"] = sorted(self.freezer.frozen)
        h = self.history[-1]
        self.log(f"round 0 (before training): {h['unsat']}/{h['total']} unsat, not proven {h['failed']}")
        self.save()
        return h["unsat"] == h["total"]

    # -- the loop ----------------------------------------------------------------------
    def run(self, resume: bool = True) -> CegisResult:
        cfg = self.cfg
        t_start = time.monotonic()
        torch.set_num_threads(int(cfg.threads))
        if resume:
            self.try_resume()
        spent_before = self.train_seconds + self.verify_seconds
        deadline = t_start + max(0.0, cfg.time_budget - spent_before)
        done = bool(self.records) and all(r.verdict == "unsat" for r in self.records.values())
        if cfg.verify_first and self.round == 0 and not self.history:
            done = self._round_zero(deadline)
        while not done and self.round < cfg.max_rounds and time.monotonic() < deadline:
            t0 = time.monotonic()
            info = self.train_round()
            self.train_seconds += time.monotonic() - t0
            self.records = self.verify_all(cfg.verify_timeout, deadline)
            verdicts = {k: r.verdict for k, r in self.records.items()}
            self.round += 1
            self.update_freeze()
            n_ok = sum(v == "unsat" for v in verdicts.values())
            self.history.append({"round": self.round, **info, "unsat": n_ok, "total": len(verdicts),
                                 "buffer": len(self.buffer), "frozen": sorted(self.freezer.frozen),
                                 "failed": sorted(k for k, v in verdicts.items() if v not in ("unsat", "deferred")),
                                 "deferred": sorted(k for k, v in verdicts.items() if v == "deferred"),
                                 "seconds": time.monotonic() - t0})
            self.log(f"round {self.round}: {n_ok}/{len(verdicts)} unsat, {len(self.history[-1]['deferred'])} "
                     f"deferred, buffer {len(self.buffer)}, not proven {self.history[-1]['failed']}")
            self.save()
            done = n_ok == len(verdicts)
        return CegisResult(dict(self.records), self.round, bool(self.records) and done, self.history,
                           self.train_seconds, self.verify_seconds, time.monotonic() - t_start, self.resumed_from)


def _round_zero_entry(records: Dict[str, QueryRecord], seconds: float) -> dict:
    verdicts = {k: r.verdict for k, r in records.items()}
    return {"round": 0, "epochs": 0, "lr": None, "loss": None, "val_violations": None,
            "unsat": sum(v == "unsat" for v in verdicts.values()), "total": len(verdicts), "buffer": 0,
            "frozen": [], "failed": sorted(k for k, v in verdicts.items() if v not in ("unsat", "deferred")),
            "deferred": sorted(k for k, v in verdicts.items() if v == "deferred"), "seconds": seconds}


def _bar(it, enabled: bool, desc: str):
    if not enabled:
        return it
    from ..progress import progress_bar
    return progress_bar(it, desc=desc, leave=False)
