"""Where the verifier calls of a pipeline run: the settings, their command-line
options and the executor they make (one definition for every command and tool).

``ExecutorSettings(backend, workers, address)``: backend "process" (a local process
pool; ``workers == 1`` is the in-process path, no executor at all) or "ray" (every
verifier call a Ray task; ``address`` ``"auto"`` / ``"host:port"`` of a running
cluster, None: a private local Ray with ``workers`` CPUs).  The settings never
change a result, only where and how fast it is computed, so they are left out of
every configuration fingerprint.

Commands add the options with :func:`add_executor_arguments` and merge them over a
config's settings with :func:`settings_from_args` (a flag left out keeps the
config's value).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

from .executor import KINDS, Executor, make_executor


class SettingsError(ValueError):
    """Unusable executor settings (flags or config fields); the message says which."""


# the TrainConfig fields that hold these settings (excluded from config fingerprints)
FIELDS = ("workers", "backend", "address")


@dataclass(frozen=True)
class ExecutorSettings:
    """backend: one of executor.KINDS; workers: >= 1 (process pool size, or the CPUs of
    a private local Ray); address: Ray only, "auto" or "host:port"."""

    backend: str = "process"
    workers: int = 1
    address: Optional[str] = None

    def __post_init__(self) -> None:
        check_settings(self.backend, self.workers, self.address)

    @property
    def fans_out(self) -> bool:
        """False for the default in-process path (one process worker)."""
        return self.backend != "process" or int(self.workers) > 1

    def make(self) -> Optional[Executor]:
        """The executor, or None for the in-process path.  Its workers run torch with
        one thread (the verifier's default; the verdicts do not depend on it).  Raises
        executor.BackendUnavailable (Ray not installed: the message says how to install
        it) or executor.ExecutorError (cluster unreachable)."""
        if not self.fans_out:
            return None
        return make_executor(self.backend, int(self.workers), self.address, init=_worker_setup, initargs=())

    def describe(self) -> Dict[str, Any]:
        return {"backend": self.backend, "workers": int(self.workers), "address": self.address}


def check_settings(backend: Any, workers: Any, address: Any, where: str = "") -> None:
    """Raise SettingsError (a ValueError) with a clear message for unusable settings (``where``: a prefix
    such as "train." naming the config fields)."""
    if backend not in KINDS:
        raise SettingsError(f"{where}backend must be one of {list(KINDS)}, got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SettingsError(f"{where}workers must be an integer >= 1, got {workers!r}")
    if address is not None:
        if backend != "ray":
            raise SettingsError(f"{where}address is for backend ray only (backend is {backend!r})")
        if not isinstance(address, str) or not address.strip():
            raise SettingsError(f"{where}address must be 'auto' or HOST:PORT, got {address!r}")


def _worker_setup() -> None:
    """Worker set-up (module level: executors import it by name): one torch thread, and
    the verifier with auto_LiRPA imported now, so that a job's wall-clock timeout (which
    counts from the start of verify()) never pays for a fresh process's imports."""
    import warnings

    import torch
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # torch.jit notices from auto_LiRPA
    torch.set_num_threads(1)
    from . import api, lirpa_adapter  # noqa: F401


def _int_at_least(text: str, least: int, what: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if n < least:
        raise argparse.ArgumentTypeError(f"expected {what}, got {n}")
    return n


def positive_int(text: str) -> int:
    """argparse type: an int >= 1 (0, negatives and non-integers are usage errors, exit 2)."""
    return _int_at_least(text, 1, "an integer >= 1")


def depth_or_off(text: str) -> Optional[int]:
    """argparse type: a split depth >= 0, or 'off' / 'none' (None)."""
    if text.strip().lower() in ("off", "none"):
        return None
    return _int_at_least(text, 0, "a depth >= 0 or 'off'")


def option_specs(what: str = "the verifier calls") -> List[Tuple[Tuple[str, ...], Dict[str, Any]]]:
    """(flags, argparse keywords) of --workers, --backend, --address; every default is
    None so that a flag left out keeps the config's value (see settings_from_args)."""
    return [
        (("--workers",), {"type": positive_int, "default": None, "metavar": "N",
                          "help": f"run {what} in N worker processes (default 1: in this process); with "
                                  f"--backend ray and no --address, the CPUs of a local Ray started for the run"}),
        (("--backend",), {"choices": list(KINDS), "default": None,
                          "help": "process: a local process pool (default); ray: every verifier call a Ray "
                                  "task (pip install 'corwa-crown[ray]')"}),
        (("--address",), {"default": None, "metavar": "ADDR",
                          "help": "with --backend ray: 'auto' or HOST:PORT of a running cluster "
                                  "(`ray start --head`); default: a local Ray for this run"}),
    ]


def add_executor_arguments(parser: argparse.ArgumentParser, what: str = "the verifier calls") -> None:
    for flags, kw in option_specs(what):
        parser.add_argument(*flags, **kw)


def settings_from_args(args, base: Optional[ExecutorSettings] = None) -> ExecutorSettings:
    """``base`` (e.g. a config's train section; default: in-process) overridden by the
    flags given.  A --backend other than ray drops the base's Ray address.  Raises
    SettingsError for unusable combinations (e.g. --address without --backend ray)."""
    base = base or ExecutorSettings()
    backend = getattr(args, "backend", None) or base.backend
    workers = getattr(args, "workers", None)
    address = getattr(args, "address", None)
    if address is None and backend == base.backend:
        address = base.address
    if address is not None and backend != "ray":
        raise SettingsError("--address needs --backend ray")
    return ExecutorSettings(backend, int(workers) if workers is not None else base.workers, address)
