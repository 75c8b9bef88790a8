"""tools/bench_bounds.py: settings parsing and instance picking (the runs themselves are
the benchmark, not a test)."""
import importlib.util
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location(
    "bench_bounds", Path(__file__).resolve().parents[3] / "tools" / "bench_bounds.py")
bench_bounds = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_bounds)


def test_parse_variant_reads_json_values():
    assert bench_bounds.parse_variant("crown") == ("crown", {})
    name, f = bench_bounds.parse_variant("a:alpha_depth=10,alpha_gap=0.05,alpha_iters=5,method=crown")
    assert name == "a" and f == {"alpha_depth": 10, "alpha_gap": 0.05, "alpha_iters": 5, "method": "crown"}
    assert bench_bounds.parse_variant("n:alpha_gap=null")[1] == {"alpha_gap": None}
    with pytest.raises(SystemExit):
        bench_bounds.parse_variant("bad:alpha_depth")
    # a misspelt field is named, not a TypeError from BabConfig later
    with pytest.raises(SystemExit, match=r"\['alpha_dpeth'\] are not BabConfig fields"):
        bench_bounds.parse_variant("typo:alpha_dpeth=3")
    with pytest.raises(SystemExit, match="give a name"):
        bench_bounds.parse_variant(":alpha_depth=3")


def test_platoon_instances_are_the_hardest_by_boxes():
    rows = bench_bounds.platoon_instances(5)
    boxes = [r["ref_boxes"] for r in rows]
    assert len(rows) == 5 and boxes == sorted(boxes, reverse=True)
    assert all(r["onnx"].is_file() and r["vnnlib"].is_file() for r in rows)
