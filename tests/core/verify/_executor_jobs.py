"""Job functions for the executor tests (importable by spawned pool processes and Ray workers)."""
import os
from pathlib import Path


def square(job):
    return int(job) ** 2


def die_once(job):
    """(value, folder): the first attempt of a multiple of 3 kills its own process, as kill -9 would."""
    value, folder = job
    marker = Path(folder) / f"{value}.started"
    if value % 3 == 0 and not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(137)
    return value ** 2


def always_die(job):
    os._exit(9)


def raise_value_error(job):
    raise ValueError(f"bad job {job}")


def pid_job(job):
    return os.getpid()


_STATE = {}


def remember_init(tag):
    _STATE["tag"] = tag
    _STATE["inits"] = _STATE.get("inits", 0) + 1


def report_init(job):
    return (_STATE.get("tag"), _STATE.get("inits", 0))
