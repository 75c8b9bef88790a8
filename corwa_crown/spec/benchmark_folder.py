"""The files of a VNN-COMP benchmark folder that every exporter shares: expected.csv
(our verifier's verdict per instance, beside instances.csv)."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Sequence

EXPECTED_COLUMNS = ["onnx", "vnnlib", "result", "time_s", "boxes", "certified_fraction"]


def write_expected_csv(out: Path, rows: Sequence[dict]) -> None:
    """``out``/expected.csv with one row per instance (columns EXPECTED_COLUMNS)."""
    with open(Path(out) / "expected.csv", "w", encoding="utf-8", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=EXPECTED_COLUMNS, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def read_expected_csv(path) -> dict:
    """{(onnx, vnnlib): row dict} from an expected.csv."""
    with open(path, newline="") as fh:
        return {(r["onnx"], r["vnnlib"]): r for r in csv.DictReader(fh)}
