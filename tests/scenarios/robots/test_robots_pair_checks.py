"""What the pair certificate's measured assumptions count, and tools/robots_dense.py's sampler
(issue 16): A1 is violated only by a robot whose obstacle / wall push acts *and* that has another
robot closer than rho_free (beyond it pair_far holds for every twist); A3 needs such a close
neighbour and another robot within pair_crowd; A2 follows from A3.  The dense sampler stays in the
query boxes, puts a quarter of its points on faces, and finds the violations of a query the
verifier refutes."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
from corwa_crown.scenarios.robots.pair_barrier import (build_pair_queries, pair_assumption_stats,
                                                       pair_free_radius)
from corwa_crown.scenarios.robots.system import RobotTeamSystem

torch.set_num_threads(1)

_spec = importlib.util.spec_from_file_location(
    "robots_dense", Path(__file__).resolve().parents[3] / "tools" / "robots_dense.py")
robots_dense = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(robots_dense)


@pytest.fixture(scope="module")
def cert():
    return RobotCertificate(RobotTeamSystem(), RobotCertConfig(), encoder="deepsets", seed=0)


def _states(positions):
    """(1, 1, q, 3) states from q (x, y) positions (heading 0)."""
    p = np.asarray(positions, dtype=np.float64)
    return np.concatenate([p, np.zeros((len(p), 1))], axis=1)[None, None]


def test_a1_counts_pushed_robots_with_a_neighbour_in_the_inner_ring(cert):
    system = cert.system
    (cx, cy, R) = cert.core.push.geom.discs[0]
    rho = pair_free_radius(cert)
    rim = [cx - R - 0.3, cy]      # inside the push band of the first disc (push_band 0.6)
    free = [1.0, -3.0]            # far from every disc and wall: no push
    assert bool((cert.core.push(torch.tensor([rim], dtype=torch.float64)) != 0).any())
    assert not bool((cert.core.push(torch.tensor([free], dtype=torch.float64)) != 0).any())
    far_away = [[18.0, 3.0], [18.0, -3.0]]
    # a pushed robot with a neighbour at 0.4 m < rho_free counts; its push-free neighbour does
    # not (that robot's half of the pair condition is what the queries prove)
    near = [rim[0] - 0.4, rim[1]]
    assert 0.4 < rho and bool((cert.core.push(torch.tensor([near], dtype=torch.float64)) == 0).all())
    a = pair_assumption_stats(system, _states([rim, near] + far_away), cert)
    assert a["A1_pushed_robot_steps"] == 1 and a["A1_violations"] == 1
    # the same pushed robot with its neighbour beyond rho_free: pair_far holds for any twist
    a = pair_assumption_stats(system, _states([rim, [rim[0] - rho - 0.01, rim[1]]] + far_away), cert)
    assert a["A1_pushed_robot_steps"] == 1 and a["A1_violations"] == 0
    # neighbours near each other but no push: nothing to count, and not crowded
    a = pair_assumption_stats(system, _states([free, [free[0] + 0.4, free[1]]] + far_away), cert)
    assert a["A1_pushed_robot_steps"] == 0 and a["A1_violations"] == 0 and a["crowded_robot_steps"] == 0
    # the coarse count (outside the push-free boxes) is never below the exact one
    assert a["A1_robot_steps_outside_pair_region"] >= a["A1_pushed_robot_steps"]


def test_crowded_needs_a_close_neighbour_and_another_beside_it(cert):
    """A3 counts a robot whose pair proof goes through the policy (a neighbour closer than rho_free)
    while another robot is within pair_crowd (L-inf): there the slot-alone reduction fails."""
    system = cert.system
    crowd, rho = cert.cfg.pair_crowd, pair_free_radius(cert)
    c = [1.0, -3.0]
    far_away = [[18.0, 3.0]]
    # robot 0 with one neighbour at 0.4 m and one at L-inf 0.45 (< crowd) on the other side
    a = pair_assumption_stats(system, _states([c, [c[0] + 0.4, c[1]], [c[0] - 0.45, c[1]]] + far_away), cert)
    assert 0.45 < crowd and a["crowded_robot_steps"] == 1
    # both neighbours beyond rho_free (0.43 m and 0.45 m, inside pair_crowd): pair_far covers both pairs
    a = pair_assumption_stats(system, _states([c, [c[0] + rho + 0.01, c[1]], [c[0] - 0.45, c[1]]] + far_away),
                              cert)
    assert a["crowded_robot_steps"] == 0


def test_dense_sampler_stays_in_the_boxes_and_hits_faces(cert):
    q = [q for q in build_pair_queries(cert, ks=[2], agnostic=True) if q.kind == "pair_barrier"][0]
    gen = torch.Generator().manual_seed(0)
    x = robots_dense.sample_query(q, 4000, gen).numpy()
    assert x.dtype == np.float64
    inside = np.zeros(len(x), dtype=bool)
    on_face = np.zeros(len(x), dtype=bool)
    for lo, hi in q.boxes:
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        ins = np.all((x >= lo) & (x <= hi), axis=1)
        inside |= ins
        on_face |= ins & np.any((x == lo) | (x == hi), axis=1)
    assert inside.all()
    # each coordinate of the first quarter snapped with probability 1/4
    expect = 1.0 - 0.75 ** q.n_in
    assert abs(on_face[:1000].mean() - expect) < 0.06 and on_face[1000:].mean() < 0.05


def test_dense_check_finds_violations_where_the_push_is_zeroed(cert):
    """With the push net zeroed the pair queries are refuted (test_robots_learned_push); dense
    sampling of the same module finds violating points, and none for the outer ring (pair_far,
    which holds for every twist)."""
    import copy
    zero = copy.deepcopy(cert)
    zero.core.agent.zero_()
    qs = {q.name: q for q in build_pair_queries(zero, ks=[1], agnostic=True)}
    follower = [n for n in qs if n.endswith("_follower")][0]
    r = robots_dense.check_query(qs[follower], 20000, seed=0)
    assert r["violations"] > 0 and r["min_output"] <= 0.0
    assert set(r["argmin"]) == set(qs[follower].input_names)
    far = robots_dense.check_query(qs["pair_far"], 20000, seed=0)
    assert far["violations"] == 0 and far["min_output"] > 0.0


def test_a2_follows_from_a3(cert):
    """A pair closer than d + 2 step_reach that is missing from a robot's nearest-first slots leaves
    that robot with two robots closer than rho_free, i.e. crowded: with the default constants the
    report says A2 follows from A3, and on dense random clusters every state with an A2 violation
    has a crowded robot (and A2 violations do occur there, so the check is not empty)."""
    from corwa_crown.scenarios.robots.pair_barrier import pair_coupling_report
    rep = pair_coupling_report(cert)
    assert rep["A2_implied_by_A3"] and rep["slot_assumption_distance"] <= rep["pair_free_radius"]
    system = cert.system
    g = torch.Generator().manual_seed(0)
    centre = torch.tensor([1.0, -3.0])
    n_a2 = 0
    for _ in range(400):
        p = centre + (torch.rand(system.q, 2, generator=g) * 2 - 1) * 0.3
        a = pair_assumption_stats(system, _states(p.numpy()), cert)
        if a["A2_violations"]:
            n_a2 += 1
            assert a["crowded_robot_steps"] > 0
    assert n_a2 > 0


def test_training_square_holds_the_verified_one(cert):
    """CEGIS samples the pair queries' hinge loss on pair_train_radius: the same queries (names,
    modules) on a square that holds the verified one; a smaller one is refused, naming the field."""
    import dataclasses as dc

    from corwa_crown.scenarios.robots.cegis import RobotCegisConfig, robot_queries
    cfg = RobotCegisConfig()
    ver = [q for q in robot_queries(cert, cfg) if q.kind == "pair_barrier"]
    tr = [q for q in robot_queries(cert, cfg, training=True) if q.kind == "pair_barrier"]
    assert [q.name for q in ver] == [q.name for q in tr]
    for v, t in zip(ver, tr):
        assert type(v.module) is type(t.module)
        vr = max(float(np.abs(hi[:2]).max()) for _, hi in v.boxes)
        trr = max(float(np.abs(hi[:2]).max()) for _, hi in t.boxes)
        assert vr == pytest.approx(pair_free_radius(cert)) and trr == pytest.approx(cfg.pair_train_radius)
    with pytest.raises(ValueError, match="pair_train_radius"):
        robot_queries(cert, dc.replace(cfg, pair_train_radius=0.35), training=True)
