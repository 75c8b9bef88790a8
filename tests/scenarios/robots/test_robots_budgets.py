"""Box budgets of the robot CEGIS (issue 17): a per-query budget in bounded boxes, not
the wall clock, decides a verdict; the barrier / pair budgets reach their queries; the
shipped configs/robots.yaml sets them; report.json says where a wall-clock cap acted."""
from __future__ import annotations

import pytest
import torch

from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
from corwa_crown.scenarios.robots.cegis import RobotCegisConfig, budget_kwargs, verify_queries
from corwa_crown.scenarios.robots.demo import RobotBudgets, budgets_report, load_budgets
from corwa_crown.scenarios.robots.queries import build_queries
from corwa_crown.scenarios.robots.system import RobotTeamSystem
from corwa_crown.systems.configio import ConfigError

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def queries():
    cert = RobotCertificate(RobotTeamSystem(), RobotCertConfig(), encoder="deepsets", seed=0)
    qs = {q.name: q for q in build_queries(cert, agnostic_barrier=True)}
    return qs["lyap_leader_n1"], qs["barrier_decrease"]


def test_shipped_config_sets_every_budget():
    conf = load_budgets()
    for b in (conf.default, conf.quick):
        assert b.max_boxes and b.max_boxes > 0 and b.barrier_max_boxes and b.barrier_max_boxes > 0
        assert b.query_timeout_s > 0 and b.barrier_timeout_s > 0 and b.budget_per_variant_s > 0
    assert conf.default.barrier_max_boxes >= conf.quick.barrier_max_boxes


def test_a_misspelt_budget_is_named(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text("system: {name: robots}\nbudgets:\n  quick: {max_boxess: 3}\n")
    with pytest.raises(ConfigError, match="max_boxess"):
        load_budgets(str(p))
    p.write_text("system: {name: robots}\n")
    assert load_budgets(str(p)).default == RobotBudgets()   # no section: the unbudgeted defaults


def test_the_budget_decides_not_the_clock(queries):
    lyap, _ = queries
    free = verify_queries([lyap], timeout=600.0, cache={})[0]
    assert free.verdict == "unsat" and free.stopped_by is None and free.boxes > 1, free
    tight = verify_queries([lyap], timeout=600.0, cache={}, max_boxes=1)[0]
    assert tight.verdict == "unknown" and tight.stopped_by == "budget", tight
    assert "budget" in tight.message
    # a budget of the boxes the free run used (search boxes <= boxes) proves it, identically
    enough = [verify_queries([lyap], timeout=600.0, cache={}, max_boxes=free.boxes)[0] for _ in range(2)]
    for r in enough:
        assert (r.verdict, r.boxes, r.certified_fraction) == (free.verdict, free.boxes, free.certified_fraction)


def test_barrier_budget_reaches_only_the_barrier_query(queries):
    lyap, barrier = queries
    res = verify_queries([lyap, barrier], timeout=600.0, cache={}, barrier_max_boxes=1)
    assert res[0].verdict == "unsat" and res[0].stopped_by is None, res[0]
    assert res[1].verdict != "unsat" and res[1].stopped_by == "budget", res[1]


def test_cegis_config_passes_its_budgets():
    cfg = RobotCegisConfig(max_boxes=7, barrier_max_boxes=8, pair_max_boxes=9)
    assert budget_kwargs(cfg) == {"max_boxes": 7, "barrier_max_boxes": 8, "pair_max_boxes": 9}


def test_budgets_report_lists_every_wall_clock_cap():
    q = lambda name, **kw: {"name": name, "verdict": "unsat", **kw}  # noqa: E731
    cegis = {"mlp": {"queries": [q("a"), q("b", stopped_by="wall_cap")], "time_budget_hit": False,
                     "other_train_seeds": [{"queries": [q("a", source="skipped")], "time_budget_hit": True}]},
             "gnn": {"queries": [q("a", stopped_by="budget")], "time_budget_hit": False}}
    cert16 = {"mlp": {"n_robots": 16, "queries": [q("c", stopped_by="wall_cap")]}}
    b = RobotBudgets(max_boxes=10, barrier_max_boxes=20)
    rep = budgets_report(b, False, cegis, cert16)
    assert rep["wall_clock_caps_hit"] == ["mlp:b", "mlp#seed1:a", "mlp@16:c"]
    assert rep["training_cut_by_time_budget"] == ["mlp#seed1"]
    assert rep["deterministic"] is False
    clean = budgets_report(b, False, {"gnn": cegis["gnn"]}, {})
    assert clean["deterministic"] is True and clean["max_boxes"] == 10
    assert budgets_report(RobotBudgets(), False, {"gnn": cegis["gnn"]}, {})["deterministic"] is False
