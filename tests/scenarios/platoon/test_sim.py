"""corwa_crown.scenarios.platoon.sim: rollouts vs hand computation, metrics on synthetic trajectories
with known answers, Monte Carlo safety of the nominal law, tables, plots, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from corwa_crown.scenarios.platoon.sim import (RolloutResult, compute_metrics, leader_profiles, monte_carlo_check,
                                               nets_controller, nominal_controller, plot_contours, plot_rollout,
                                               policies_controller, rollout, rollout_values, simulate_table)
from corwa_crown.scenarios.platoon.leader import ConstantSpeed
from corwa_crown.systems import make

torch.set_num_threads(1)
PNG_SIG = b"\x89PNG\r\n\x1a\n"


class FixedSpeeds:
    """A leader profile returning given speeds (for hand-computed examples)."""

    def __init__(self, speeds):
        self.v = np.asarray(speeds, dtype=np.float64)

    def speeds(self, n_steps, batch=1, seed=None):
        assert self.v.size == n_steps + 1
        return np.tile(self.v, (batch, 1))


def _result(system, s, v, v0):
    """RolloutResult from (T+1, q) spacing/speed arrays and (T+1,) leader speeds (one run)."""
    s, v = np.asarray(s, float), np.asarray(v, float)
    states = np.stack([s, v], axis=-1)[None]
    T = s.shape[0] - 1
    return RolloutResult(states, np.asarray(v0, float)[None], np.zeros((1, T, s.shape[1])), system.dt, {})


# -- rollout -------------------------------------------------------------------------------

def test_rollout_matches_hand_computed_two_steps():
    sys2 = make("platoon", n_followers=2)
    x0 = np.array([[20.0, 14.0], [18.0, 16.0]])
    r = rollout(sys2, nominal_controller(sys2), FixedSpeeds([15.0, 15.5, 16.0]), x0, n_steps=2)
    # u = 0.3 (s - 20) + 1.5 (v_pred - v); s+ = s + 0.1 (v_pred - v); v+ = v + 0.1 u (by hand)
    expected = np.array([[[20.0, 14.0], [18.0, 16.0]],
                         [[20.1, 14.15], [17.8, 15.64]],
                         [[20.235, 14.3555], [17.651, 15.3505]]])
    np.testing.assert_allclose(r.states[0], expected, atol=1e-12)
    np.testing.assert_allclose(r.u[0], [[1.5, -3.6], [2.055, -2.895]], atol=1e-12)
    np.testing.assert_allclose(r.v0[0], [15.0, 15.5, 16.0])
    assert r.states.dtype == np.float64 and r.states.shape == (1, 3, 2, 2) and r.u.shape == (1, 2, 2)


def test_rollout_saturates_and_records_applied_control():
    s1 = make("platoon", n_followers=1)
    r = rollout(s1, lambda x, v0: torch.full((x.shape[0], 1), 9.0, dtype=x.dtype), ConstantSpeed(15.0, 0.1),
                np.array([[[20.0, 15.0]]]), n_steps=3)
    np.testing.assert_allclose(r.u[0, :, 0], 5.0)  # u_max = 5
    np.testing.assert_allclose(r.states[0, :, 0, 1], [15.0, 15.5, 16.0, 16.5], atol=1e-12)


def test_rollout_rejects_bad_shapes():
    s1 = make("platoon", n_followers=1)
    with pytest.raises(ValueError, match="x0 must be"):
        rollout(s1, nominal_controller(s1), ConstantSpeed(15.0, 0.1), np.zeros((4, 2, 2)), n_steps=2)
    with pytest.raises(ValueError, match="controller returned shape"):
        rollout(s1, lambda x, v0: torch.zeros(x.shape[0], 3), ConstantSpeed(15.0, 0.1), np.ones((2, 1, 2)), 2)


def test_nets_controller_batched_matches_nominal_at_init():
    from corwa_crown.scenarios.platoon.nets import build_platoon_nets
    s = make("platoon")
    nets = build_platoon_nets(s)  # pi_net_scale 0: policy = clipped nominal law (float32)
    x0 = np.array([[[12.0, 17.0], [25.0, 13.0], [20.0, 15.0]]] * 2)
    a = rollout(s, nets_controller(s, nets), ConstantSpeed(15.0, 0.1), x0, 20)
    b = rollout(s, nominal_controller(s), ConstantSpeed(15.0, 0.1), x0, 20)
    np.testing.assert_allclose(a.states, b.states, atol=1e-4)
    c = rollout(s, policies_controller(s, list(nets.pi)), ConstantSpeed(15.0, 0.1), x0, 20)
    np.testing.assert_array_equal(a.states, c.states)
    V, h = rollout_values(s, nets, a)
    assert V.shape == (21, 3) and h.shape == (21, 3) and np.all(np.isfinite(V))


# -- metrics -------------------------------------------------------------------------------

def test_ttc_constant_closing_speed_and_rmse():
    s1 = make("platoon", n_followers=1)
    T = 50
    k = np.arange(T + 1)
    s = 30.0 - 0.1 * k  # closing at 1 m/s: s+ = s - 0.1
    v = np.full(T + 1, 16.0)
    v0 = np.full(T + 1, 15.0)
    m = compute_metrics(s1, _result(s1, s[:, None], v[:, None], v0), ttc_cap_s=100.0)
    assert m["avg_ttc_s"] == pytest.approx(np.mean(s / 1.0))
    assert m["min_ttc_s"] == pytest.approx(s[-1])
    assert m["ttc_samples"] == T + 1
    assert m["tracking_rmse"] == pytest.approx(1.0)          # v - v0 = 1 everywhere
    assert m["tracking_rmse_vstar"] == pytest.approx(1.0)    # v* = 15
    # a cap below every TTC makes each sample the cap
    assert compute_metrics(s1, _result(s1, s[:, None], v[:, None], v0), ttc_cap_s=10.0)["avg_ttc_s"] == \
        pytest.approx(10.0)


def test_ttc_ignores_opening_and_rmse_mixed():
    s1 = make("platoon", n_followers=1)
    s = np.array([20.0, 20.0, 20.0, 20.0])
    v = np.array([15.0, 17.0, 14.0, 19.0])   # closing 0, 2, -1, 4 vs the leader at 15
    v0 = np.full(4, 15.0)
    m = compute_metrics(s1, _result(s1, s[:, None], v[:, None], v0))
    assert m["ttc_samples"] == 2
    assert m["avg_ttc_s"] == pytest.approx(0.5 * (20 / 2 + 20 / 4))
    assert m["tracking_rmse"] == pytest.approx(np.sqrt((0 + 4 + 1 + 16) / 4))
    m0 = compute_metrics(s1, _result(s1, s[:, None], np.full((4, 1), 14.0), v0))
    assert m0["avg_ttc_s"] is None and m0["ttc_samples"] == 0


def test_ttc_uses_predecessor_follower_speed():
    s2 = make("platoon", n_followers=2)
    s = np.array([[20.0, 10.0]] * 3)
    v = np.array([[15.0, 17.0]] * 3)   # follower 2 closes on follower 1 at 2 m/s; follower 1 not closing
    m = compute_metrics(s2, _result(s2, s, v, np.full(3, 15.0)))
    assert m["ttc_samples"] == 3 and m["avg_ttc_s"] == pytest.approx(5.0)


def test_collision_and_unsafe_detection():
    s2 = make("platoon", n_followers=2)  # s_min = 5
    s = np.array([[20.0, 20.0], [6.0, 20.0], [4.9, 20.0], [20.0, -0.5], [20.0, 20.0]])
    v = np.full((5, 2), 15.0)
    m = compute_metrics(s2, _result(s2, s, v, np.full(5, 15.0)))
    assert m["unsafe_samples"] == 2 and m["any_unsafe"] and m["unsafe_runs"] == 1
    assert m["collision_samples"] == 1 and m["any_collision"]
    assert m["min_spacing_m"] == pytest.approx(-0.5)
    safe = compute_metrics(s2, _result(s2, np.full((5, 2), 5.0), v, np.full(5, 15.0)))
    assert not safe["any_unsafe"] and safe["unsafe_samples"] == 0  # s = s_min is not unsafe (s < s_min is)


def test_goal_time_first_step_after_which_it_stays():
    s1 = make("platoon", n_followers=1)  # goal s in [15, 25], v in [12.5, 17.5]
    s = np.array([10.0, 16.0, 14.0, 15.0, 20.0, 20.0])  # enters at 1, leaves at 2, stays from 3
    v = np.full(6, 15.0)
    m = compute_metrics(s1, _result(s1, s[:, None], v[:, None], v))
    assert m["goal_time_s"] == pytest.approx(3 * s1.dt)
    v_bad = v.copy()
    v_bad[-1] = 18.0  # leaves the goal box (speed) at the last sample: never settled
    m2 = compute_metrics(s1, _result(s1, s[:, None], v_bad[:, None], v))
    assert m2["goal_time_s"] is None and m2["goal_reached_runs"] == 0
    m3 = compute_metrics(s1, _result(s1, np.full((6, 1), 20.0), v[:, None], v))
    assert m3["goal_time_s"] == 0.0


def test_goal_time_needs_every_follower():
    s2 = make("platoon", n_followers=2)
    s = np.array([[20.0, 10.0], [20.0, 10.0], [20.0, 16.0], [20.0, 20.0]])
    m = compute_metrics(s2, _result(s2, s, np.full((4, 2), 15.0), np.full(4, 15.0)), per_run=True)
    assert m["goal_time_s"] == pytest.approx(2 * s2.dt)
    assert m["per_run"]["goal_time_s"] == [pytest.approx(2 * s2.dt)]


# -- Monte Carlo, table --------------------------------------------------------------------

def test_nominal_never_unsafe_over_1000_random_initial_states():
    s = make("platoon")  # configured leader: constant 15 m/s
    mc = monte_carlo_check(s, nominal_controller(s), n_runs=1000, n_steps=2000, seed=0)
    assert mc["runs"] == 1000
    assert mc["unsafe_runs"] == 0
    assert mc["goal_reached_runs"] == 1000
    assert mc["stayed_in_operating_box_runs"] == 1000
    assert mc["min_spacing_m"] > s.cfg.s_min


def test_monte_carlo_detects_an_unsafe_controller():
    s = make("platoon")
    # full throttle: every follower runs into its predecessor
    bad = lambda x, v0: torch.full((x.shape[0], s.q), s.cfg.u_max, dtype=x.dtype)  # noqa: E731
    mc = monte_carlo_check(s, bad, n_runs=50, n_steps=200, seed=1)
    assert mc["unsafe_runs"] == 50 and mc["goal_reached_runs"] == 0 and mc["stayed_in_operating_box_runs"] == 0


def test_table_one_row_per_controller_and_profile_same_seeds():
    s = make("platoon")
    nom = nominal_controller(s)
    ctrls = {"nominal": nom, "nominal_copy": lambda x, v0: nom(x, v0), "gentle": lambda x, v0: 0.5 * nom(x, v0)}
    profs = {k: p for k, p in leader_profiles(s).items() if k in ("random", "trace")}
    rows, md = simulate_table(s, ctrls, profs, seeds=[0, 1], n_steps=100, n_runs=4)
    assert sorted((r["controller"], r["profile"]) for r in rows) == sorted(
        (c, p) for c in ctrls for p in profs)
    assert all(r["runs"] == 8 and r["steps"] == 100 for r in rows)
    by = {(r["controller"], r["profile"]): r for r in rows}
    for p in profs:  # same initial states and leader speeds for every controller
        assert by[("nominal", p)]["tracking_rmse"] == by[("nominal_copy", p)]["tracking_rmse"]
        assert by[("nominal", p)]["tracking_rmse"] != by[("gentle", p)]["tracking_rmse"]
    data_lines = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| controller")]
    assert len(data_lines) == len(rows)
    json.dumps(rows)  # JSON-able


def test_pooled_rows_pool_every_profile_and_paper_table_lists_them():
    from corwa_crown.scenarios.platoon.sim.table import PAPER_TABLE1, POOLED, paper_table
    s = make("platoon")
    nom = nominal_controller(s)
    ctrls = {"nominal": nom, "cooperative (certified)": lambda x, v0: 0.5 * nom(x, v0)}
    profs = {k: p for k, p in leader_profiles(s).items() if k in ("random", "trace")}
    rows, _ = simulate_table(s, ctrls, profs, seeds=[0], n_steps=60, n_runs=3, pooled=True)
    by = {(r["controller"], r["profile"]): r for r in rows}
    for c in ctrls:
        pooled = by[(c, POOLED)]
        assert pooled["runs"] == 6
        # RMSE over equally many samples per profile: the root of the mean of the squares
        want = np.sqrt(np.mean([by[(c, p)]["tracking_rmse"] ** 2 for p in profs]))
        assert pooled["tracking_rmse"] == pytest.approx(want, rel=1e-9)
    md = paper_table(rows)
    lines = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| controller")]
    assert len(lines) == 2
    assert f"{PAPER_TABLE1['nominal'][1]:.4f}" in lines[0] and f"{PAPER_TABLE1['cooperative'][2]:.2f}" in lines[1]


# -- plots, CLI ----------------------------------------------------------------------------

def _is_png(p):
    b = p.read_bytes()
    return p.stat().st_size > 1000 and b[:8] == PNG_SIG


def test_plots_are_png(tmp_path):
    from corwa_crown.scenarios.platoon.nets import build_platoon_nets
    s = make("platoon")
    nets = build_platoon_nets(s)
    r = rollout(s, nets_controller(s, nets), leader_profiles(s)["random"],
                np.array([[[12.0, 17.0], [25.0, 13.0], [20.0, 15.0]]]), 100)
    V, h = rollout_values(s, nets, r)
    p1 = plot_rollout(r, s, tmp_path / "a.png")
    p2 = plot_rollout(r, s, tmp_path / "b.png", V, h)
    p3 = plot_contours(nets, s, 1, tmp_path / "c.png", n_grid=21)
    assert all(_is_png(p) for p in (p1, p2, p3))
    with pytest.raises(ValueError, match="V must have shape"):
        plot_rollout(r, s, tmp_path / "d.png", V[:-1], h)


def test_cli_simulate_with_cert_dir(tmp_path, capsys):
    from corwa_crown.cli import main
    from corwa_crown.scenarios.platoon.nets import build_platoon_nets
    s = make("platoon")
    cert = tmp_path / "cert"
    cert.mkdir()
    assert main(["simulate", "--cert-dir", str(cert), "--out", str(tmp_path / "o")]) == 2
    assert "no weights file" in capsys.readouterr().err
    torch.save({"bogus": torch.zeros(1)}, cert / "nets.pt")
    assert main(["simulate", "--cert-dir", str(cert), "--out", str(tmp_path / "o")]) == 2
    assert "do not match" in capsys.readouterr().err
    torch.save(build_platoon_nets(s).state_dict(), cert / "nets.pt")
    out = tmp_path / "out"
    rc = main(["simulate", "--cert-dir", str(cert), "--out", str(out), "--steps", "40", "--runs", "3",
               "--mc-runs", "20", "--plot-steps", "30", "--profiles", "constant", "random"])
    assert rc == 0
    data = json.loads((out / "table.json").read_text())
    assert {(r["controller"], r["profile"]) for r in data["rows"]} == {
        (c, p) for c in ("nominal", "certified") for p in ("constant", "random")}
    assert data["monte_carlo"]["certified"]["runs"] == 20
    assert (out / "table.md").read_text().count("| certified |") == 3  # 2 table rows + 1 Monte Carlo row
    assert _is_png(out / "rollout_certified.png") and _is_png(out / "contours_certified_agent3.png")


def test_cli_reads_cegis_checkpoint_and_rejects_bad_args(tmp_path, capsys):
    from corwa_crown.cli import main
    from corwa_crown.scenarios.platoon.nets import build_platoon_nets
    s = make("platoon")
    nets = build_platoon_nets(s)
    with torch.no_grad():  # make the certified policy differ from the nominal law
        for p in nets.pi[0].net.parameters():
            p.add_(0.3)
    (tmp_path / "cert" / "checkpoints").mkdir(parents=True)
    torch.save({"round": 3, "nets": nets.state_dict(), "generator": torch.Generator().get_state()},
               tmp_path / "cert" / "checkpoints" / "last.pt")
    out = tmp_path / "o"
    assert main(["simulate", "--cert-dir", str(tmp_path / "cert"), "--out", str(out), "--steps", "30", "--runs",
                 "2", "--mc-runs", "0", "--no-plots", "--profiles", "random"]) == 0
    rows = {r["controller"]: r for r in json.loads((out / "table.json").read_text())["rows"]}
    assert rows["certified"]["tracking_rmse"] != rows["nominal"]["tracking_rmse"]  # the loaded weights are used
    assert main(["simulate", "--steps", "0", "--out", str(out)]) == 2
    assert "--steps must be >= 1" in capsys.readouterr().err
    assert main(["simulate", "--cert-dir", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_extended_ttc_exposure():
    s1 = make("platoon", n_followers=1)
    s = np.array([20.0, 4.0, 2.0, 6.0, 1.0])
    v = np.array([15.0, 17.0, 17.0, 17.0, 15.0])  # TTC: -, 2, 1, 3, - (closing 2 m/s on samples 1..3)
    m = compute_metrics(s1, _result(s1, s[:, None], v[:, None], np.full(5, 15.0)), ttc_threshold_s=2.5)
    assert m["tet_s"] == pytest.approx(2 * s1.dt)                       # TTC 2 and 1 are <= 2.5
    assert m["tit_s2"] == pytest.approx(s1.dt * ((2.5 - 2.0) + (2.5 - 1.0)))


def test_shipped_certified_controller_1000_runs_safe_and_settle():
    """The learned policies of the shipped certified tanh certificate (every query
    unsat): 1000 random initial states in X_I, 2000 steps, under the configured
    (constant) leader and under the random leader the certificate allows."""
    from pathlib import Path
    from corwa_crown.certify import load_certificate
    d = Path(__file__).resolve().parents[3] / "vnnlib" / "corwa_platoon" / "certificates" / "tanh"
    cert = load_certificate(d)
    assert cert.report["all_unsat"]
    for leader in (None, leader_profiles(cert.system)["random"]):
        mc = monte_carlo_check(cert.system, nets_controller(cert.system, cert.nets), n_runs=1000, n_steps=2000,
                               seed=0, leader=leader)
        assert mc["unsafe_runs"] == 0 and mc["min_spacing_m"] > cert.system.cfg.s_min
        assert mc["goal_reached_runs"] == 1000 and mc["stayed_in_operating_box_runs"] == 1000
