"""Platoon dynamics, generic interface, registry, configs, leader profiles, nominal control."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from corwa_crown.scenarios.platoon.system import load_platoon_config
from corwa_crown.systems import (Box, ConfigError, InterconnectedSystem, make, register,
                                 registered)
from corwa_crown.scenarios.platoon.leader import (LeaderConfig, RandomAcceleration, RecordedTrace, generate_trace,
                                                  read_trace_csv)
from corwa_crown.scenarios.platoon.system import PlatoonConfig, PlatoonSystem
from corwa_crown.scenarios.platoon.leader import DEFAULT_TRACE, make_leader

ROOT = Path(__file__).resolve().parents[3]
torch.set_num_threads(1)


def test_one_step_by_hand():
    sys = make("platoon")
    x = torch.tensor([[[18.0, 16.0], [22.0, 14.0], [20.0, 15.5]]], dtype=torch.float64)
    v0 = torch.tensor([15.0], dtype=torch.float64)
    u = torch.tensor([[1.0, -2.0, 7.0]], dtype=torch.float64)  # 7 saturates to 5
    xn = sys.step(x, v0, u)
    T = 0.1
    expect = np.array([[18.0 + T * (15.0 - 16.0), 16.0 + T * 1.0],
                       [22.0 + T * (16.0 - 14.0), 14.0 + T * -2.0],
                       [20.0 + T * (14.0 - 15.5), 15.5 + T * 5.0]])
    np.testing.assert_allclose(xn[0].numpy(), expect, rtol=0, atol=1e-12)
    assert xn.shape == (1, 3, 2)


def test_vectorised_step_matches_generic_step_and_control_affine_form():
    sys = make("platoon", n_followers=4)
    g = torch.Generator().manual_seed(1)
    B = 64
    x = torch.stack([sys.operating_box(i).sample(B, g, torch.float64) for i in range(4)], 1)
    v0 = sys.leader_agent.state_box.sample(B, g, torch.float64)[:, 0]
    u = (torch.rand((B, 4, 1), generator=g, dtype=torch.float64) - 0.5) * 20
    fast = sys.step(x, v0, u)
    generic = InterconnectedSystem.step(sys, x, v0.unsqueeze(1), u)
    np.testing.assert_allclose(fast.numpy(), generic.numpy(), atol=1e-12)
    # the overridden step_local equals the base f + g u form
    ws = sys.observations(x, v0.unsqueeze(1))
    uc = sys.clip_control(u)
    for i in range(4):
        a = sys.step_local(i, x[:, i], ws[i], uc[:, i])
        b = InterconnectedSystem.step_local(sys, i, x[:, i], ws[i], uc[:, i])
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-12)


def test_step_shape_errors():
    sys = make("platoon")
    with pytest.raises(ValueError, match="x must be"):
        sys.step(torch.zeros(2, 2, 2), torch.zeros(2), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="leader speed"):
        sys.step(torch.zeros(2, 3, 2), torch.zeros(3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="u must be"):
        sys.step(torch.zeros(2, 3, 2), torch.zeros(2), torch.zeros(2, 4))


def test_neighbourhood_structure_and_observation_boxes():
    sys = make("platoon")
    assert sys.neighbours(0)[0].exogenous and sys.neighbours(0)[0].index == 0
    assert [nb.index for nb in sys.neighbours(2)] == [1] and not sys.neighbours(2)[0].exogenous
    with pytest.raises(IndexError):
        sys.neighbours(3)
    # w_i is the predecessor speed: its box is the leader range or the operating v range
    assert np.allclose(sys.observation_box(0).lo, [13.5]) and np.allclose(sys.observation_box(1).hi, [21.0])
    x = torch.tensor([[[20.0, 11.0], [20.0, 12.0], [20.0, 13.0]]])
    ws = sys.observations(x, torch.tensor([[15.0]]))
    assert [float(w) for w in ws] == [15.0, 11.0, 12.0]


def test_registry():
    assert "platoon" in registered()
    sys = make("platoon", n_followers=5, leader={"kind": "random"})
    assert isinstance(sys, PlatoonSystem) and sys.q == 5
    assert make("platoon", config=PlatoonConfig(n_followers=2)).q == 2
    with pytest.raises(KeyError, match="unknown system"):
        make("no-such-system")
    with pytest.raises(ValueError, match="already registered"):
        register("platoon", lambda **k: None)
    with pytest.raises(ConfigError, match="n_folowers"):
        make("platoon", n_folowers=3)


def test_yaml_config_and_errors(tmp_path):
    cfg = load_platoon_config(str(ROOT / "configs" / "platoon.yaml"))
    assert cfg.n_followers == 3 and cfg.dt == 0.1 and cfg.s_min == 5.0 and cfg.u_max == 5.0
    assert cfg.operating.s == [0.0, 40.0] and cfg.leader.accel_range == [-1.0, 1.0]
    bad = tmp_path / "bad.yaml"
    bad.write_text("system:\n  leader:\n    speed_range: [13, 'fast']\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: system.leader.speed_range\[1\]"):
        load_platoon_config(str(bad))
    bad.write_text("system:\n  initial: {s: [1, 50], v: [13, 17]}\n")
    with pytest.raises(ConfigError, match="initial box"):
        load_platoon_config(str(bad))


def test_box_minus_interior_covers_complement():
    outer = Box(np.array([0.0, 9.0]), np.array([40.0, 21.0]))
    inner = Box(np.array([15.0, 12.5]), np.array([25.0, 17.5]))
    parts = outer.minus_interior(inner)
    assert len(parts) == 4
    pts = outer.sample(20000, torch.Generator().manual_seed(0), torch.float64).numpy()
    in_parts = np.any([p.contains(pts) for p in parts], axis=0)
    interior = np.all((pts > inner.lo) & (pts < inner.hi), axis=1)
    assert np.all(in_parts | interior) and not np.any(in_parts & interior)


def _rollout_nominal(sys, x0, v0s):
    x = x0
    traj = [x]
    for k in range(v0s.shape[1] - 1):
        u = sys.nominal_control(x, v0s[:, k])
        x = sys.step(x, v0s[:, k], u)
        traj.append(x)
    return torch.stack(traj, 1)  # (B, K+1, q, 2)


def test_nominal_controller_stabilises_and_stays_safe():
    sys = make("platoon")
    g = torch.Generator().manual_seed(0)
    ib = sys.initial_box(0)
    corners = torch.tensor([[a, b] for a in (ib.lo[0], ib.hi[0]) for b in (ib.lo[1], ib.hi[1])],
                           dtype=torch.float64)
    # every combination of corners over the three followers, plus random initial states
    idx = torch.cartesian_prod(*[torch.arange(4)] * 3)
    x_c = corners[idx]
    x_r = torch.stack([ib.sample(200, g, torch.float64) for _ in range(3)], 1)
    x0 = torch.cat([x_c, x_r], 0)
    v0s = torch.full((x0.shape[0], 601), 15.0, dtype=torch.float64)
    tr = _rollout_nominal(sys, x0, v0s)
    assert not bool(sys.is_unsafe(tr).any()), f"min spacing {float(tr[..., 0].min())}"
    op = sys.operating_box(0)
    assert bool((tr[..., 0] >= op.lo[0]).all() and (tr[..., 0] <= op.hi[0]).all())
    assert bool((tr[..., 1] >= op.lo[1]).all() and (tr[..., 1] <= op.hi[1]).all())
    final = tr[:, -1]
    assert float((final[..., 0] - 20.0).abs().max()) < 1e-2
    assert float((final[..., 1] - 15.0).abs().max()) < 1e-2


def test_random_leader_respects_assumption():
    cfg = LeaderConfig(kind="random", speed=15.0, speed_range=[13.5, 16.5], accel_range=[-1.0, 1.0], hold_steps=5)
    prof = make_leader(cfg, 0.1)
    assert isinstance(prof, RandomAcceleration)
    v = prof.speeds(2000, batch=8, seed=3)
    a = np.diff(v, axis=1) / 0.1
    assert v.shape == (8, 2001)
    assert v.min() >= 13.5 - 1e-12 and v.max() <= 16.5 + 1e-12
    assert a.min() >= -1.0 - 1e-9 and a.max() <= 1.0 + 1e-9
    assert v.std() > 0.2  # it actually moves
    np.testing.assert_array_equal(v, prof.speeds(2000, batch=8, seed=3))


def test_trace_generator_and_shipped_trace(tmp_path):
    p1 = generate_trace(tmp_path / "a.csv", duration_s=20, sample_s=0.5, v_lo=13.6, v_hi=16.4, a_max=0.8, seed=0)
    p2 = generate_trace(tmp_path / "b.csv", duration_s=20, sample_s=0.5, v_lo=13.6, v_hi=16.4, a_max=0.8, seed=0)
    assert p1.read_text() == p2.read_text()
    # the shipped file is what the documented call produces
    p3 = generate_trace(tmp_path / "c.csv", duration_s=60, sample_s=0.5, v_lo=13.6, v_hi=16.4, a_max=0.8, seed=0)
    assert p3.read_text() == DEFAULT_TRACE.read_text()
    t, s = read_trace_csv(DEFAULT_TRACE)
    assert t[0] == 0.0 and t[-1] == 60.0 and np.all(np.diff(t) > 0)
    prof = RecordedTrace(DEFAULT_TRACE, 0.1)
    chk = prof.check_bounds([13.5, 16.5], [-1.0, 1.0])
    assert chk["speed_ok"] and chk["accel_ok"], chk
    v = prof.speeds(100, batch=3, seed=1)
    assert v.shape == (3, 101) and v.min() >= 13.5
    tight = prof.check_bounds([14.5, 15.5], [-0.1, 0.1])
    assert not tight["speed_ok"] and not tight["accel_ok"]
    lp = make_leader(LeaderConfig(kind="trace", trace_csv="leader_trace.csv"), 0.1)
    assert isinstance(lp, RecordedTrace)


def test_trace_csv_errors_name_the_line(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("time_s,speed_mps\n0,15\n1,abc\n")
    with pytest.raises(ValueError, match=r"t.csv:3"):
        read_trace_csv(p)
    p.write_text("time,speed\n0,15\n1,16\n")
    with pytest.raises(ValueError, match=r"t.csv:1: header"):
        read_trace_csv(p)
    p.write_text("time_s,speed_mps\n0,15\n0,16\n")
    with pytest.raises(ValueError, match=r"t.csv:3: time"):
        read_trace_csv(p)


def _speed_overshoot_along_chain(headway: float, q: int = 6) -> np.ndarray:
    """Leader speed steps 15 -> 16 m/s; per follower the worst |v_i - 16| after
    the follower first comes within 0.01 m/s of 16 (overshoot), and the peak
    deviation of v_i from the leader."""
    sys = make("platoon", n_followers=q, nominal={"k_s": 0.3, "k_v": 1.5, "headway": headway})
    x = torch.tensor([[[20.0, 15.0]] * q], dtype=torch.float64)
    peaks = np.zeros(q)
    for _ in range(600):
        u = sys.nominal_control(x, torch.tensor([16.0], dtype=torch.float64))
        x = sys.step(x, torch.tensor([16.0], dtype=torch.float64), u)
        peaks = np.maximum(peaks, (x[0, :, 1] - 16.0).numpy())
    return peaks


def test_time_headway_law_is_string_stable_constant_spacing_is_not():
    # constant spacing: speeds overshoot the new leader speed, more so down the chain
    cs = _speed_overshoot_along_chain(0.0)
    assert cs[0] > 0.01 and np.all(np.diff(cs) > 0)
    # time headway (0.3, 1.5, 1.0): monotone response, no follower overshoots
    th = _speed_overshoot_along_chain(1.0)
    assert np.all(th <= 1e-9)


def test_nominal_gains_validation():
    with pytest.raises(ConfigError, match="headway"):
        make("platoon", nominal={"k_s": 0.3, "k_v": 1.5, "headway": -1.0})
