"""The robot queries on an executor (issue 18): their modules travel to worker
processes, and the verdicts and box counts are those of the in-process loop."""
from __future__ import annotations

import torch

from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
from corwa_crown.scenarios.robots.cegis import verify_queries
from corwa_crown.scenarios.robots.queries import build_queries
from corwa_crown.scenarios.robots.system import RobotTeamSystem
from corwa_crown.verify.executor_options import ExecutorSettings

torch.set_num_threads(1)


def test_robot_queries_verify_alike_in_two_worker_processes():
    cert = RobotCertificate(RobotTeamSystem(), RobotCertConfig(), encoder="deepsets", seed=2)
    # level / goal / unsafe-set queries and one decrease query through the policy (3.5k
    # boxes): each decided in a few seconds, far under the 60 s wall-clock cap, so the
    # box counts must agree exactly
    keep = ("lyap_leader_n1", "barrier_unsafe", "lyap_level", "lyap_goal")
    qs = [q for q in build_queries(cert) if q.name in keep]
    assert len(qs) == 4
    serial = verify_queries(qs, 60.0)
    ex = ExecutorSettings("process", 2).make()
    try:
        fanned = verify_queries(qs, 60.0, executor=ex)
    finally:
        ex.close()
    got = [(r.name, r.verdict, r.boxes, r.source) for r in fanned]
    assert got == [(r.name, r.verdict, r.boxes, r.source) for r in serial]
    assert all(r.verdict != "error" for r in fanned), [r.message for r in fanned if r.verdict == "error"]
    # not vacuous: at least one query was settled by the verifier itself
    assert any(r.source == "verify" and r.verdict in ("unsat", "sat") for r in serial)
