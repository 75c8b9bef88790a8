"""Leader speed profiles for the platoon (the leader is an exogenous agent).

Every profile produces speed sequences ``v0[b, k]`` (m/s) on the grid t = k*dt
that respect the certificate's leader assumption: v0 in [v_lo, v_hi] and
(v0[k+1] - v0[k]) / dt in [a_lo, a_hi] for all k.

Recorded traces are CSV files with a header line ``time_s,speed_mps`` and one
row per sample: strictly increasing time in seconds (any spacing), speed in m/s.
They are linearly interpolated onto the dt grid (so the grid acceleration never
exceeds the largest segment slope) and held at the last value after the end.
:func:`generate_trace` writes such a file deterministically from a seed; the
shipped ``corwa_crown/scenarios/platoon/data/leader_trace.csv`` was made by
``generate_trace(path, duration_s=60, sample_s=0.5, v_lo=13.6, v_hi=16.4,
a_max=0.8, seed=0)``.
"""
from __future__ import annotations

import abc
import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import numpy as np

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_TRACE = DATA_DIR / "leader_trace.csv"


@dataclass
class LeaderConfig:
    """Leader model; the ranges are what the certificate assumes.

    kind: "constant" | "random" | "trace".  speed_range, accel_range: [lo, hi]
    (m/s, m/s^2).  initial_speed_range: leader speed at t=0.  speed: the constant
    speed (kind constant) and start speed (kind random).  hold_steps: a random
    acceleration is held for this many steps.  trace_csv: path of a recorded trace
    (relative paths are taken from the package data folder first, then the CWD).
    """

    kind: str = "constant"
    speed: float = 15.0
    speed_range: List[float] = field(default_factory=lambda: [13.5, 16.5])
    accel_range: List[float] = field(default_factory=lambda: [-1.0, 1.0])
    initial_speed_range: Optional[List[float]] = None
    hold_steps: int = 10
    trace_csv: Optional[str] = None

    def __post_init__(self) -> None:
        if self.kind not in ("constant", "random", "trace"):
            raise ValueError(f"kind must be constant, random or trace, got {self.kind!r}")
        for name in ("speed_range", "accel_range"):
            r = getattr(self, name)
            if len(r) != 2 or r[0] > r[1]:
                raise ValueError(f"{name} must be [lo, hi] with lo <= hi, got {r}")
        if not (self.accel_range[0] <= 0.0 <= self.accel_range[1]):
            raise ValueError(f"accel_range must contain 0, got {self.accel_range}")
        if self.initial_speed_range is None:
            self.initial_speed_range = list(self.speed_range)
        lo, hi = self.initial_speed_range
        if lo > hi or lo < self.speed_range[0] or hi > self.speed_range[1]:
            raise ValueError(f"initial_speed_range {self.initial_speed_range} must lie in speed_range {self.speed_range}")
        if not (self.speed_range[0] <= self.speed <= self.speed_range[1]):
            raise ValueError(f"speed {self.speed} outside speed_range {self.speed_range}")
        if self.hold_steps < 1:
            raise ValueError(f"hold_steps must be >= 1, got {self.hold_steps}")


class LeaderProfile(abc.ABC):
    """Generates leader speed sequences."""

    dt: float

    @abc.abstractmethod
    def speeds(self, n_steps: int, batch: int = 1, seed: Optional[int] = None) -> np.ndarray:
        """(batch, n_steps + 1) float64 speeds at t = 0, dt, ..., n_steps*dt."""


class ConstantSpeed(LeaderProfile):
    def __init__(self, speed: float, dt: float) -> None:
        self.speed, self.dt = float(speed), float(dt)

    def speeds(self, n_steps: int, batch: int = 1, seed: Optional[int] = None) -> np.ndarray:
        return np.full((batch, n_steps + 1), self.speed)


class RandomAcceleration(LeaderProfile):
    """Piecewise-constant random accelerations, uniform in accel_range, each held
    ``hold_steps`` steps, cut back where needed so the speed stays in speed_range
    (the cut acceleration lies between 0 and the drawn one, so still in range)."""

    def __init__(self, start: float, speed_range: List[float], accel_range: List[float],
                 dt: float, hold_steps: int = 10) -> None:
        self.start, self.dt, self.hold = float(start), float(dt), int(hold_steps)
        self.v_lo, self.v_hi = map(float, speed_range)
        self.a_lo, self.a_hi = map(float, accel_range)

    def speeds(self, n_steps: int, batch: int = 1, seed: Optional[int] = None) -> np.ndarray:
        rng = np.random.default_rng(seed)
        v = np.empty((batch, n_steps + 1))
        v[:, 0] = self.start
        a = np.zeros(batch)
        for k in range(n_steps):
            if k % self.hold == 0:
                a = rng.uniform(self.a_lo, self.a_hi, size=batch)
            # feasible accelerations keeping v in range; contains 0 when v is in range
            a_k = np.clip(a, (self.v_lo - v[:, k]) / self.dt, (self.v_hi - v[:, k]) / self.dt)
            v[:, k + 1] = np.clip(v[:, k] + self.dt * a_k, self.v_lo, self.v_hi)
        return v


def read_trace_csv(path: str | Path) -> tuple:
    """(time_s (K,), speed_mps (K,)) from a trace CSV; errors name file and line."""
    p = Path(path)
    times, speeds = [], []
    with p.open("r", encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != ["time_s", "speed_mps"]:
            raise ValueError(f"{p}:1: header must be 'time_s,speed_mps', got {header!r}")
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 2:
                raise ValueError(f"{p}:{lineno}: expected 2 columns, got {len(row)}")
            try:
                t, s = float(row[0]), float(row[1])
            except ValueError:
                raise ValueError(f"{p}:{lineno}: not numbers: {row!r}") from None
            if not (np.isfinite(t) and np.isfinite(s)):
                raise ValueError(f"{p}:{lineno}: non-finite value {row!r}")
            if times and t <= times[-1]:
                raise ValueError(f"{p}:{lineno}: time {t} not after previous {times[-1]}")
            times.append(t)
            speeds.append(s)
    if len(times) < 2:
        raise ValueError(f"{p}: a trace needs at least 2 rows")
    return np.asarray(times), np.asarray(speeds)


def generate_trace(path: str | Path, duration_s: float = 60.0, sample_s: float = 0.5,
                   v_lo: float = 13.5, v_hi: float = 16.5, a_max: float = 0.8, seed: int = 0) -> Path:
    """Write a synthetic, reproducible 'recorded' leader trace CSV.

    A random walk on accelerations (clipped to |a| <= a_max, steered back from the
    speed limits) sampled every ``sample_s`` seconds, starting at the mid speed.
    Speeds stay in [v_lo, v_hi] and every segment slope is within a_max."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / sample_s))
    v = np.empty(n + 1)
    v[0] = 0.5 * (v_lo + v_hi)
    a = 0.0
    for k in range(n):
        a = float(np.clip(0.7 * a + rng.normal(0.0, 0.4 * a_max), -a_max, a_max))
        lo = max(-a_max, (v_lo - v[k]) / sample_s)
        hi = min(a_max, (v_hi - v[k]) / sample_s)
        a = float(np.clip(a, lo, hi))
        v[k + 1] = v[k] + sample_s * a
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", encoding="utf-8", newline="") as fh:
        fh.write("time_s,speed_mps\n")
        for k in range(n + 1):
            fh.write(f"{k * sample_s:.3f},{v[k]:.6f}\n")
    return p


class RecordedTrace(LeaderProfile):
    """A CSV trace resampled to dt.  Batch rows start at different offsets
    (uniform random sample index, seeded) so a batch sees different stretches."""

    def __init__(self, path: str | Path, dt: float) -> None:
        self.path = Path(path)
        self.dt = float(dt)
        self.time_s, self.speed_mps = read_trace_csv(self.path)

    def grid(self) -> np.ndarray:
        """Speeds interpolated on t = time_s[0] + k*dt up to the last sample."""
        t = np.arange(self.time_s[0], self.time_s[-1] + 1e-9, self.dt)
        return np.interp(t, self.time_s, self.speed_mps)

    def check_bounds(self, speed_range: List[float], accel_range: List[float], tol: float = 1e-9) -> dict:
        """Whether the resampled trace meets the leader assumption (with numbers)."""
        g = self.grid()
        a = np.diff(g) / self.dt
        return {
            "speed_min": float(g.min()), "speed_max": float(g.max()),
            "accel_min": float(a.min()) if a.size else 0.0, "accel_max": float(a.max()) if a.size else 0.0,
            "speed_ok": bool(g.min() >= speed_range[0] - tol and g.max() <= speed_range[1] + tol),
            "accel_ok": bool(a.size == 0 or (a.min() >= accel_range[0] - tol and a.max() <= accel_range[1] + tol)),
        }

    def speeds(self, n_steps: int, batch: int = 1, seed: Optional[int] = None) -> np.ndarray:
        g = self.grid()
        rng = np.random.default_rng(seed)
        starts = np.zeros(batch, dtype=int) if seed is None else rng.integers(0, len(g), size=batch)
        idx = np.minimum(starts[:, None] + np.arange(n_steps + 1)[None, :], len(g) - 1)
        return g[idx]


def resolve_trace_path(name: str) -> Path:
    """Package data folder first, then as given (relative to the CWD)."""
    p = Path(name)
    if not p.is_absolute() and (DATA_DIR / p.name).exists() and not p.exists():
        return DATA_DIR / p.name
    if p.exists():
        return p
    raise FileNotFoundError(f"leader trace '{name}' not found (looked in {DATA_DIR} and the CWD)")


def make_leader(cfg: LeaderConfig, dt: float) -> LeaderProfile:
    """The profile described by ``cfg`` (a registry is overkill for three kinds)."""
    if cfg.kind == "constant":
        return ConstantSpeed(cfg.speed, dt)
    if cfg.kind == "random":
        return RandomAcceleration(cfg.speed, cfg.speed_range, cfg.accel_range, dt, cfg.hold_steps)
    path = resolve_trace_path(cfg.trace_csv) if cfg.trace_csv else DEFAULT_TRACE
    prof = RecordedTrace(path, dt)
    chk = prof.check_bounds(cfg.speed_range, cfg.accel_range)
    if not (chk["speed_ok"] and chk["accel_ok"]):
        raise ValueError(f"leader trace {path} violates the leader assumption: {chk}")
    return prof
