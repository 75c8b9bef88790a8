"""The source side of reuse: a verified certificate held in memory.

:class:`SourceCertificate` is everything the reuse step needs about a verified
q-agent certificate, independent of how it was stored:

* ``system``: the source :class:`InterconnectedSystem` (its sets, dynamics, graph);
* the frozen coefficients the verified queries were built with: ``Lambda``,
  ``Upsilon`` (q, q), ``delta``, ``b`` (domain levels, used in the guards and in
  ``init_level``) and ``c_hat`` (goal level used in ``goal``), all float64;
* ``verdicts``: query name (``"<kind>_<follower>"``, e.g. ``"lyapunov_2"``) ->
  verdict string (only ``"unsat"`` counts as proven);
* ``net_keys``: per agent, a fingerprint of its nets V_i, h_i, pi_i (every number
  and every constant the forward pass uses, see :func:`module_fingerprint`);
  two agents with equal keys compute exactly the same functions;
* optionally ``nets`` (the :class:`CertificateNets`, needed only to run the
  transferred controllers) and ``source_seconds`` (one-off cost of producing it).

:func:`source_from_nets` builds one from live nets (coefficients frozen the way
``build_conditions(live=False)`` freezes them); tests and benchmarks combine it
with :func:`fake_verdicts`, which claims verdicts WITHOUT verifying anything.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
from torch import nn

from ..certificate.checks import goal_levels
from ..certificate.conditions import KINDS, CertificateConfig, freeze_coefficients, level_rule
from ..systems.base import InterconnectedSystem


def module_fingerprint(module: nn.Module) -> str:
    """sha1 over a module tree: class names, scalar attributes (floats, ints,
    strings, bools, tuples of them: e.g. the platoon priors keep their constants
    as Python floats, outside the state_dict) and every state_dict tensor (bytes,
    dtype, shape).  Equal fingerprints mean the same function (up to sha1)."""
    h = hashlib.sha1()
    for name, sub in module.named_modules():
        h.update(f"<{name}:{type(sub).__module__}.{type(sub).__qualname__}>".encode())
        for k in sorted(vars(sub)):
            if k.startswith("_") or k == "training":
                continue
            v = vars(sub)[k]
            if isinstance(v, (bool, int, float, str)) or (
                    isinstance(v, tuple) and all(isinstance(t, (bool, int, float, str)) for t in v)):
                h.update(f"{k}={v!r};".encode())
    for name, t in sorted(module.state_dict().items()):
        a = t.detach().cpu()
        h.update(f"{name}|{a.dtype}|{tuple(a.shape)}".encode())
        h.update(a.contiguous().numpy().tobytes())
    return h.hexdigest()


def agent_net_key(nets, i: int) -> str:
    """Fingerprint of agent i's (V_i, h_i, pi_i)."""
    h = hashlib.sha1()
    for k in ("V", "h", "pi"):
        h.update(module_fingerprint(getattr(nets, k)[i]).encode())
    return h.hexdigest()


@dataclass
class SourceCertificate:
    """A verified q-agent certificate (see the module docstring for the fields).
    Agent indices are 0-based; query names use 1-based follower numbers."""

    system: InterconnectedSystem
    Lambda: np.ndarray
    Upsilon: np.ndarray
    delta: np.ndarray
    b: np.ndarray
    c_hat: np.ndarray
    verdicts: Dict[str, str]
    net_keys: List[str]
    nets: Optional[object] = None
    kinds: Sequence[str] = tuple(KINDS)
    origin: str = "in-memory"
    source_seconds: Optional[float] = None
    info: Dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        q = int(self.system.q)
        self.Lambda = np.asarray(self.Lambda, dtype=np.float64)
        self.Upsilon = np.asarray(self.Upsilon, dtype=np.float64)
        if self.Lambda.ndim == 2 and self.Lambda.shape[0] == self.Lambda.shape[1] and \
                self.Lambda.shape[0] > q and self.Lambda.shape[0] % q == 0:
            raise ValueError(f"{self.origin}: the certificate has {self.Lambda.shape[0] // q} Lyapunov components "
                             f"per agent (nets.V_components; Lambda is {self.Lambda.shape}); reuse maps one "
                             f"component per agent and does not handle vector certificates yet")
        for name in ("Lambda", "Upsilon"):
            if getattr(self, name).shape != (q, q):
                raise ValueError(f"{self.origin}: {name} must be ({q}, {q}), got {getattr(self, name).shape}")
        for name in ("delta", "b", "c_hat"):
            v = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if v.shape != (q,):
                raise ValueError(f"{self.origin}: {name} must have {q} entries, got {v.shape[0]}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{self.origin}: {name} has non-finite entries")
            setattr(self, name, v)
        if len(self.net_keys) != q:
            raise ValueError(f"{self.origin}: need {q} net keys, got {len(self.net_keys)}")
        missing = [k for k in KINDS if k not in self.kinds]
        if missing:
            # the theorem needs every kind; agents are then refused, not the object
            self.info.setdefault("missing_kinds", missing)

    @property
    def q(self) -> int:
        return int(self.system.q)

    def query_names(self, i: int) -> List[str]:
        """Names of the queries the theorem needs for agent i (all kinds)."""
        return [f"{k}_{i + 1}" for k in KINDS]

    def unproven(self, i: int) -> List[str]:
        """'name: verdict' for each of agent i's needed queries that is not 'unsat'."""
        out = []
        for n in self.query_names(i):
            v = self.verdicts.get(n)
            if v != "unsat":
                out.append(f"{n}: {'missing' if v is None else repr(v)}")
        return out


def fake_verdicts(system: InterconnectedSystem, verdict: str = "unsat") -> Dict[str, str]:
    """Every query of every agent set to ``verdict``.  NOTHING IS VERIFIED: for
    tests and for timing the reuse step in isolation only."""
    return {f"{k}_{i + 1}": verdict for i in range(system.q) for k in KINDS}


def source_from_nets(system: InterconnectedSystem, nets, verdicts: Dict[str, str],
                     cert: Optional[CertificateConfig] = None, b: Optional[np.ndarray] = None,
                     c_hat: Optional[np.ndarray] = None, origin: str = "in-memory",
                     source_seconds: Optional[float] = None) -> SourceCertificate:
    """Freeze ``nets``' couplings exactly as ``build_conditions(live=False)`` does
    (b by the config's level rule unless ``b`` given; goal level c unless ``c_hat`` given)."""
    cert = cert or CertificateConfig()
    if b is None and cert.levels == "init":
        b = level_rule(system, cert)(nets)
    gf = cert.goal_factors(system.q)
    if c_hat is None and np.any(gf != 1.0):
        c_hat = gf * goal_levels(nets.Lambda.numpy(), nets.delta.numpy())
    co = freeze_coefficients(nets, cert.beta, b, c_hat).get()
    return SourceCertificate(system, co["Lambda"], co["Upsilon"], co["delta"], co["b"], co["c"], dict(verdicts),
                             [agent_net_key(nets, i) for i in range(system.q)], nets=nets,
                             kinds=tuple(cert.kinds), origin=origin, source_seconds=source_seconds)


def tie_agents(nets, src: int, dst: Sequence[int]) -> None:
    """Copy agent ``src``'s V, h, pi weights into each agent of ``dst`` (in place).

    A source can only be extended beyond its length if two consecutive followers
    have identical nets (see maps.py); this makes a set of nets of that form."""
    with torch.no_grad():
        for j in dst:
            for k in ("V", "h", "pi"):
                getattr(nets, k)[j].load_state_dict(getattr(nets, k)[src].state_dict())


def share_agents(nets, src: int, dst: Sequence[int]) -> None:
    """Make agents ``dst`` use the very same V, h, pi module objects as ``src``
    (in place), so training updates them together and they stay identical:
    the weight sharing a reusable source needs (followers 2..q sharing nets).
    Coupling rows stay per agent.  ``nets.parameters()`` lists shared
    parameters once, so optimisers are unaffected."""
    for j in dst:
        for k in ("V", "h", "pi"):
            getattr(nets, k)[j] = getattr(nets, k)[src]


def set_couplings(source: SourceCertificate, lam_diag: float, lam_off: float, mu_diag: float, mu_off: float,
                  delta: float, b: float, c_hat: float) -> SourceCertificate:
    """The same source with uniform coupling values on its own graph (diagonal,
    and every edge (i, j) of the source graph).  For tests/benchmarks: the
    verdicts are kept, so use it only with :func:`fake_verdicts`."""
    q = source.q
    L, U = np.diag(np.full(q, float(lam_diag))), np.diag(np.full(q, float(mu_diag)))
    for i in range(q):
        for nb in source.system.neighbours(i):
            if not nb.exogenous:
                L[i, nb.index], U[i, nb.index] = float(lam_off), float(mu_off)
    return SourceCertificate(source.system, L, U, np.full(q, float(delta)), np.full(q, float(b)),
                             np.full(q, float(c_hat)), dict(source.verdicts), list(source.net_keys),
                             nets=source.nets, kinds=tuple(source.kinds), origin=source.origin,
                             source_seconds=source.source_seconds, info=dict(source.info))


def source_from_certificate(cert, where) -> SourceCertificate:
    """A :class:`SourceCertificate` from a loaded certificate (``corwa_crown.certify.
    load_certificate``): coefficients are re-frozen from the weights exactly as the
    verified modules were (``freeze_coefficients``) and compared with the report's
    checks.coefficients; verdicts come from the report's queries.  ``where`` names
    the report in errors."""
    rep = cert.report
    queries = rep.get("queries")
    if not isinstance(queries, list):
        raise ValueError(f"{where}: field 'queries' must be a list of per-query records")
    verdicts = {}
    for n, qr in enumerate(queries):
        if not isinstance(qr, dict) or "name" not in qr or "verdict" not in qr:
            raise ValueError(f"{where}: queries[{n}] needs 'name' and 'verdict'")
        verdicts[str(qr["name"])] = str(qr["verdict"])
    src = source_from_nets(cert.system, cert.nets, verdicts, cert.config.certificate, origin=str(cert.path or where),
                           source_seconds=(rep.get("times") or {}).get("total_s"))
    co = ((rep.get("checks") or {}).get("coefficients")) or {}
    for key, mine in (("Lambda", src.Lambda), ("Upsilon", src.Upsilon), ("delta", src.delta), ("b", src.b),
                      ("c", src.c_hat)):
        if key in co:
            theirs = np.asarray(co[key], dtype=np.float64)
            if theirs.shape != mine.shape or not np.allclose(theirs, mine, rtol=1e-12, atol=1e-15):
                raise ValueError(f"{where}: checks.coefficients.{key} does not match the coefficients frozen "
                                 f"from nets.pt ({theirs.tolist()} vs {mine.tolist()})")
    src.info.update(report_ok=rep.get("ok"), report_all_unsat=rep.get("all_unsat"))
    return src
