"""The one report writer: report.json (JSON-safe numbers) and summary.md beside it.

Every pipeline (``certify``, the scenario plug-ins' certification runs, reuse) writes
its report through :func:`write_report`, so reports share one encoding: numpy
scalars and arrays become plain numbers and lists, NaN becomes null and +-inf
becomes +-1e308 (JSON has neither)."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Optional, Union

import numpy as np


def jsonable(v):
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, float) and not np.isfinite(v):
        return None if np.isnan(v) else (1e308 if v > 0 else -1e308)
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return jsonable(dataclasses.asdict(v))
    if isinstance(v, Path):
        return str(v)
    try:  # a number-like object (e.g. a 0-d tensor)
        return jsonable(float(v))
    except (TypeError, ValueError):
        raise TypeError(f"report value of type {type(v).__name__} is not JSON-able: {v!r}") from None



def print_json(report: dict, out: Optional[Union[str, Path]] = None) -> str:
    """Print ``report`` as indented JSON (encoded as :func:`jsonable`) and, with ``out``, write the
    same text there (parent folders created).  For the tools that print their results."""
    txt = json.dumps(jsonable(report), indent=1)
    print(txt)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(txt)
    return txt


def write_report(out: Union[str, Path], report: dict, summary_md: Optional[str] = None) -> Path:
    """Write ``out``/report.json (and ``out``/summary.md if given); returns the JSON path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "report.json"
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(jsonable(report), fh, indent=2)
    if summary_md is not None:
        (out / "summary.md").write_text(summary_md)
    return path
