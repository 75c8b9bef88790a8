"""tools/bench_boxes.py: collecting {name, verdict, boxes} from the report forms it reads
and diffing two collections (the runs themselves are measurements, not tests)."""
import importlib.util
import json
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[3] / "tools"
sys.path.insert(0, str(TOOLS))
spec = importlib.util.spec_from_file_location("bench_boxes", TOOLS / "bench_boxes.py")
bench_boxes = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_boxes)


def _write(path: Path, obj) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return str(path)


def test_collect_reads_demo_band_robot_benchmark_and_bench_load_forms(tmp_path):
    _write(tmp_path / "demo" / "report.json",
           {"queries": [{"name": "lyapunov_1", "verdict": "unsat", "boxes": 40}]})
    band = _write(tmp_path / "band" / "report.json",
                  {"queries": [{"name": "band_lyapunov_1", "verdict": "unsat", "bab_boxes": 23814, "n_boxes": 6}]})
    robots = _write(tmp_path / "robots.json",
                    {"verification": {v: {"queries": [{"name": "barrier_safe", "verdict": "unsat", "boxes": 3}]}
                                      for v in ("mlp", "gnn")}})
    bench = _write(tmp_path / "bench.json", {"rows": [{"onnx": "onnx/a.onnx", "vnnlib": "vnnlib/a.vnnlib",
                                                       "result": "sat", "boxes": 0}]})
    (tmp_path / "expected.csv").write_text("onnx,vnnlib,result,time_s,boxes,certified_fraction\n"
                                           "onnx/a.onnx,vnnlib/a.vnnlib,unsat,1.0,7,1.0\n")
    c = bench_boxes.collect([str(tmp_path / "demo"), band, f"robots={robots}", bench,
                             str(tmp_path / "expected.csv")])
    jobs = c["jobs"]
    assert set(jobs) == {"demo", "band", "robots", "bench", "expected"}
    assert jobs["demo"]["entries"] == [{"name": "lyapunov_1", "verdict": "unsat", "boxes": 40}]
    assert jobs["band"]["entries"][0]["boxes"] == 23814          # bab_boxes, not the 6 case boxes
    assert [e["name"] for e in jobs["robots"]["entries"]] == ["barrier_safe",
                                                              "barrier_safe@/verification/gnn/queries"]
    assert jobs["bench"]["entries"] == [{"name": "onnx/a.onnx,vnnlib/a.vnnlib", "verdict": "sat", "boxes": 0}]
    assert jobs["expected"]["entries"][0] == {"name": "onnx/a.onnx,vnnlib/a.vnnlib", "verdict": "unsat", "boxes": 7}
    assert jobs["robots"]["summary"] == {"queries": 2, "verdicts": {"unsat": 2}, "boxes": 6, "with_box_count": 2}

    # bench_load's JSON: one job per command, and the batch part, from the pass asked for
    bl = _write(tmp_path / "load.json", {
        "all_identical": False,
        "batch": {"rows": [{"instance": "onnx/a.onnx,vnnlib/a.vnnlib", "quiet": "unsat", "busy": "unsat",
                            "quiet_boxes": 7, "busy_boxes": 8}]},
        "commands": {"band": {"rows": [{"query": "band_lyapunov_1", "quiet": "unsat (23814 boxes)",
                                        "busy": "timeout (100 boxes)"},
                                       {"query": "x", "quiet": "unsat", "busy": None}]}}})
    q = bench_boxes.collect([f"after={bl}"])["jobs"]
    assert set(q) == {"after/batch", "after/band"}
    assert q["after/batch"]["entries"][0]["boxes"] == 7
    assert q["after/band"]["entries"] == [{"name": "band_lyapunov_1", "verdict": "unsat", "boxes": 23814},
                                          {"name": "x", "verdict": "unsat", "boxes": None}]
    b = bench_boxes.collect([bl], which="busy")["jobs"]
    assert b["band"]["entries"][0] == {"name": "band_lyapunov_1", "verdict": "timeout", "boxes": 100}
    assert b["band"]["entries"][1]["verdict"] is None


def test_diff_reports_changed_verdicts_grown_boxes_and_one_sided_queries(tmp_path, capsys):
    before = _write(tmp_path / "old" / "report.json", {"queries": [
        {"name": "a", "verdict": "unsat", "boxes": 10}, {"name": "b", "verdict": "timeout", "boxes": 500},
        {"name": "gone", "verdict": "unsat", "boxes": 1}]})
    after = _write(tmp_path / "new" / "report.json", {"queries": [
        {"name": "a", "verdict": "unsat", "boxes": 12}, {"name": "b", "verdict": "unsat", "boxes": 300},
        {"name": "new", "verdict": "unsat", "boxes": 2}]})
    d = bench_boxes.diff(bench_boxes.collect([before]), bench_boxes.collect([after]))
    (name, j), = d["jobs"].items()
    assert name == "old -> new"                      # one job each side: compared whatever their names
    assert j["verdict_changed"] == ["b"]
    assert j["only_before"] == ["gone"] and j["only_after"] == ["new"]
    assert (j["common"], j["boxes_common_before"], j["boxes_common_after"]) == (2, 510, 312)
    assert (j["grew"], j["shrank"], j["same_boxes"]) == (1, 1, 0)
    rows = {r["name"]: r for r in j["rows"]}
    assert rows["a"]["delta"] == 2 and rows["gone"]["verdict_after"] is None and rows["new"]["delta"] is None

    # jobs of the same names are paired, the others listed; a collection file is read back as it is
    coll = tmp_path / "c.json"
    assert bench_boxes.main(["collect", f"x={before}", f"y={after}", "--out", str(coll)]) == 0
    capsys.readouterr()
    d = bench_boxes.diff(bench_boxes.collect([str(coll)]), bench_boxes.collect([f"x={after}"]))
    assert list(d["jobs"]) == ["x"] and d["unmatched_jobs"] == {"before": ["y"], "after": []}
    assert bench_boxes.main(["diff", before, after, "--markdown"]) == 0
    md = capsys.readouterr().out
    assert "| b | timeout | unsat **(changed)** | 500 | 300 | -200 |" in md
    assert "1 needed more boxes, 1 fewer, 0 the same" in md
