"""tools/bench_load.py: reading verdicts from report.json files and comparing passes
(the runs themselves are the benchmark, not a test)."""
import importlib.util
from pathlib import Path

spec = importlib.util.spec_from_file_location(
    "bench_load", Path(__file__).resolve().parents[3] / "tools" / "bench_load.py")
bench_load = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_load)


def test_report_verdicts_reads_certify_and_band_forms():
    certify_like = {"queries": [{"name": "lyap_1", "agent": 1, "condition": "lyapunov", "verdict": "unsat"},
                                {"agent": 2, "condition": "barrier", "verdict": "timeout"}],
                    "reverify": {"tanh_cert_barrier_1": {"verdict": "unsat", "seconds": 1.0}},
                    "seed": 0}
    v = bench_load.report_verdicts(certify_like)
    assert v["lyap_1"] == "unsat"
    assert v["agent2/barrier"] == "timeout"
    assert v["/reverify/tanh_cert_barrier_1"] == "unsat"
    assert len(v) == 3
    # with a box count the search size is part of what must repeat
    v = bench_load.report_verdicts({"queries": [{"name": "q", "verdict": "unsat", "boxes": 12}]})
    assert v == {"q": "unsat (12 boxes)"}
    # band-certify's report calls the count bab_boxes
    v = bench_load.report_verdicts({"queries": [{"name": "band_lyapunov_1", "verdict": "unsat",
                                                 "bab_boxes": 23814}]})
    assert v == {"band_lyapunov_1": "unsat (23814 boxes)"}


def _pass(rows):
    return {"rows": rows, "wall_s": 1.0, "loadavg_before": [0, 0, 0], "loadavg_after": [0, 0, 0]}


def test_compare_batch_flags_any_difference():
    a = {"i1": {"verdict": "unsat", "search_boxes": 10, "certified_fraction": 1.0, "stopped_by": None, "time_s": 1}}
    same = bench_load.compare_batch(_pass(a), _pass({"i1": dict(a["i1"], time_s=5)}))
    assert same["identical"] and same["differing"] == []
    other = bench_load.compare_batch(_pass(a), _pass({"i1": dict(a["i1"], search_boxes=11)}))
    assert not other["identical"] and other["differing"] == ["i1"]
    cap = bench_load.compare_batch(_pass(a), _pass({"i1": dict(a["i1"], verdict="timeout",
                                                                 stopped_by="wall_cap")}))
    assert not cap["identical"] and cap["stopped_by_wall_cap"] == ["i1"]


def test_compare_command_needs_verdicts_on_both_sides():
    q = {"rc": 0, "wall_s": 1, "verdicts": {"a": "unsat"}, "loadavg_before": [], "loadavg_after": [],
         "output_tail": ""}
    assert bench_load.compare_command(q, dict(q))["identical"]
    assert not bench_load.compare_command(q, dict(q, verdicts={"a": "timeout"}))["identical"]
    assert not bench_load.compare_command(dict(q, verdicts={}), dict(q, verdicts={}))["identical"]


def test_report_verdicts_keeps_every_variant_of_a_robot_report():
    # the robot report repeats the query names per encoder and for the 16-robot team;
    # before, only the first of each name was compared (58 of 318 in a quick run)
    def variant(boxes):
        return {"queries": [{"name": "barrier_decrease", "verdict": "unsat", "boxes": boxes},
                            {"name": "lyap_leader_n0", "verdict": "unknown", "boxes": 7}]}
    rep = {"verification": {"mlp": variant(10), "gnn": variant(11)},
           "verification_16_robots": {"mlp": variant(12)}}
    e = bench_load.report_entries(rep)
    assert len(e) == 6
    assert e["barrier_decrease"] == {"verdict": "unsat", "boxes": 10}
    assert e["barrier_decrease@/verification/gnn/queries"] == {"verdict": "unsat", "boxes": 11}
    assert e["barrier_decrease@/verification_16_robots/mlp/queries"]["boxes"] == 12
    v = bench_load.report_verdicts(rep)
    assert v["barrier_decrease@/verification/gnn/queries"] == "unsat (11 boxes)"
    # a box count that changes in one variant only is a difference
    q = {"rc": 0, "wall_s": 1, "verdicts": v, "loadavg_before": [], "loadavg_after": [], "output_tail": ""}
    rep["verification"]["gnn"]["queries"][0]["boxes"] = 13
    b = dict(q, verdicts=bench_load.report_verdicts(rep))
    cmp = bench_load.compare_command(q, b)
    assert not cmp["identical"]
    assert [d["query"] for d in cmp["differing"]] == ["barrier_decrease@/verification/gnn/queries"]
    # the same name twice in one list is kept too
    e = bench_load.report_entries({"q": [{"name": "a", "verdict": "unsat"}, {"name": "a", "verdict": "sat"},
                                         {"name": "a", "verdict": "unknown", "boxes": 3}]})
    assert e == {"a": {"verdict": "unsat", "boxes": None}, "a@/q": {"verdict": "sat", "boxes": None},
                 "a@/q[2]": {"verdict": "unknown", "boxes": 3}}
