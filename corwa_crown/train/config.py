"""Typed settings of the CEGIS training loop (YAML section ``train``).

Units: seconds for every time budget; margins are in the units of the condition
outputs (see corwa_crown.certificate.conditions: lyapunov / barrier outputs are
one-step differences, i.e. already multiplied by T).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional

from ..certificate.conditions import KINDS

# Hinge margins (the paper's slacks eps_1..eps_5): training asks y >= margin so
# that the verifier, which needs y > 0, has room.  One-step conditions are ~T
# times smaller than the level conditions, hence the smaller defaults.
# The Lyapunov margin must stay well below T * delta: at x* the output is at most
# T * delta (V(x*) = 0), so a larger margin asks for the impossible there.
_DEFAULT_MARGINS = {"lyapunov": 0.0002, "barrier": 0.0005, "barrier_init": 0.02, "barrier_unsafe": 0.01,
                    "domain": 0.05, "init_level": 0.01, "goal": 0.005}
# Which family of the paper's loss each kind belongs to (sigma_2: DL-VCLF, sigma_3: DL-VCBF).
FAMILY = {"lyapunov": "clf", "init_level": "clf", "goal": "clf", "domain": "clf",
          "barrier": "cbf", "barrier_init": "cbf", "barrier_unsafe": "cbf"}


@dataclass
class LossConfig:
    """L = sigma_ctrl L_ctrl + sigma_clf L_DL-VCLF + sigma_cbf L_DL-VCBF.

    Each family term is the mean over its conditions of
    mean_samples sum_outputs relu(margin_kind - y) / scale_kind, plus
    cex_weight times the same on the counterexample buffer.  L_ctrl is the mean
    squared distance of pi_i to the nominal law on the local box, in units of
    u_max^2 (so it is O(1))."""

    sigma_ctrl: float = 0.05
    sigma_clf: float = 1.0
    sigma_cbf: float = 1.0
    cex_weight: float = 1.0
    margins: Dict[str, float] = field(default_factory=lambda: dict(_DEFAULT_MARGINS))
    scales: Dict[str, float] = field(default_factory=lambda: {"lyapunov": 0.01, "barrier": 0.01})

    def __post_init__(self) -> None:
        for name in ("sigma_ctrl", "sigma_clf", "sigma_cbf", "cex_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.loss.{name} must be >= 0, got {getattr(self, name)}")
        for table in ("margins", "scales"):
            d = getattr(self, table)
            bad = [k for k in d if k not in KINDS]
            if bad:
                raise ValueError(f"train.loss.{table}: unknown kinds {bad}; allowed {list(KINDS)}")
        merged = dict(_DEFAULT_MARGINS)
        merged.update(self.margins)
        self.margins = merged
        if any(v < 0 for v in self.margins.values()):
            raise ValueError(f"train.loss.margins must be >= 0, got {self.margins}")
        if any(v <= 0 for v in self.scales.values()):
            raise ValueError(f"train.loss.scales must be > 0, got {self.scales}")

    def margin(self, kind: str) -> float:
        return float(self.margins.get(kind, 0.0))

    def scale(self, kind: str) -> float:
        return float(self.scales.get(kind, 1.0))


@dataclass
class TrainConfig:
    """CEGIS settings; the defaults fit a small system (a few agents with 2-4 states)
    in minutes on 2 cores, the paper's values are in brackets.

    n_samples 4000 [30000] uniform samples per condition, val_fraction [0.2];
    lr 3e-3 [1e-3] decayed by lr_decay per round; epochs 25 [<= 50] per round,
    max_rounds 20 [<= 100]; cex_variants [20] Gaussian variants per counterexample
    with standard deviation cex_sigma * (box width), clipped to the box;
    cooperative=False: diagonal Lambda / Upsilon (the non-cooperative baseline).
    freeze_certified: once all conditions of an agent and of every agent it reads
    are proven, that agent's nets and coupling row stop changing (its proofs then
    stay valid and are not re-run).  Time limits: verify_timeout per query,
    time_budget for the whole loop (s); box budgets: verify_max_boxes per query in the
    rounds, final_max_boxes in the final pass (deterministic: the timeouts become caps)."""

    seed: int = 0
    n_samples: int = 4000
    val_fraction: float = 0.2
    batch_size: int = 250
    lr: float = 3e-3
    lr_decay: float = 0.95
    epochs: int = 25
    max_rounds: int = 20
    cex_variants: int = 20
    cex_sigma: float = 0.02
    cex_per_query: int = 32          # worst points kept per attacked query per round
    buffer_cap: int = 20000          # counterexample points kept per condition (oldest dropped)
    buffer_batch: int = 256
    attack_samples: int = 4096       # uniform probes per box before PGD
    attack_restarts: int = 16
    attack_steps: int = 30
    verify_timeout: float = 30.0
    # Work budgets in bounded boxes per query (None: unlimited).  With a budget the
    # verdicts are the same on a quiet or a busy machine; the timeouts and time budgets
    # then only act as wall-clock safety caps, reported as such (report.json).
    verify_max_boxes: Optional[int] = None
    final_max_boxes: Optional[int] = None
    final_timeout: float = 60.0      # per-query timeout of the last verification pass
    final_budget: float = 300.0      # total seconds of the last verification pass
    time_budget: float = 600.0       # defaults sized for a small system (a few agents, 2-4 states)
    cooperative: bool = True
    train_policy: bool = True        # False: pi_i keep their initial weights (the nominal law when pi_net_scale = 0);
                                     # their parameters' requires_grad is switched off and stays off
    # verify the initial certificate before any training (round 0); a designed
    # certificate that already holds is then kept exactly as designed
    verify_first: bool = False
    freeze_certified: bool = True
    early_stop: bool = True          # leave the epoch loop once no sample violates any margin
    lazy_verify: bool = True         # run the verifier only for agents that survive the attacks
    threads: int = 1
    progress: bool = True
    # parameters kept at their initial (prior / designed) values: fnmatch patterns over
    # CertificateNets.named_parameters(), e.g. "Lambda.*", "delta.*", "V.*.R.weight"
    fixed_parameters: List[str] = field(default_factory=list)
    # > 0: attacked queries without a violation still add their points with output below
    # near_margin x (the kind's loss margin) to the buffer (room for the verifier)
    near_margin: float = 0.0
    # verifier search settings for the CEGIS and final passes (fields of verify.bab.BabConfig,
    # e.g. max_multi_split, attack_every); empty: the verifier's defaults
    bab: Dict[str, float] = field(default_factory=dict)
    loss: LossConfig = field(default_factory=LossConfig)
    # Where the verifier calls of the rounds and the final pass run (verify.executor_options):
    # backend "process" with workers 1 is this process (default); workers > 1 a local process
    # pool; "ray" Ray tasks on the cluster at address (None: a local Ray with `workers` CPUs).
    # They change no verdict, box count or trained net (left out of certify.config_fingerprint).
    workers: int = 1
    backend: str = "process"
    address: Optional[str] = None

    def __post_init__(self) -> None:
        pos = ("n_samples", "batch_size", "epochs", "max_rounds", "buffer_cap", "buffer_batch",
               "attack_samples", "attack_restarts", "attack_steps", "threads")
        for name in pos:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"train.val_fraction must be in [0, 1), got {self.val_fraction}")
        if not (self.lr > 0 and 0 < self.lr_decay <= 1):
            raise ValueError(f"train.lr must be > 0 and lr_decay in (0, 1], got {self.lr}, {self.lr_decay}")
        from ..verify.bab import BabConfig
        bad = sorted(set(self.bab) - set(BabConfig.__dataclass_fields__))
        if bad:
            raise ValueError(f"train.bab: unknown BabConfig fields {bad}")
        if self.near_margin < 0:
            raise ValueError(f"train.near_margin must be >= 0, got {self.near_margin}")
        if self.cex_variants < 0 or self.cex_sigma < 0 or self.cex_per_query < 0:
            raise ValueError("train.cex_variants, cex_sigma, cex_per_query must be >= 0")
        if not (self.verify_timeout > 0 and self.final_timeout > 0 and self.time_budget > 0 and self.final_budget > 0):
            raise ValueError("train.verify_timeout, final_timeout, final_budget, time_budget must be > 0")
        from ..verify.executor_options import check_settings
        check_settings(self.backend, self.workers, self.address, where="train.")

    def executor_settings(self):
        """The verify.executor_options.ExecutorSettings of these fields."""
        from ..verify.executor_options import ExecutorSettings
        return ExecutorSettings(self.backend, int(self.workers), self.address)
