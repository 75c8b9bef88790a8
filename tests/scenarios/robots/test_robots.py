"""Robot team (issue #6, system layer): neighbourhoods, dynamics, config, APF
nominal law, rollout metrics, encoders over neighbour slots, surrogate error."""
from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from corwa_crown.systems import ConfigError, InterconnectedSystem, make, registered
from corwa_crown.systems.base import Box
from corwa_crown.systems.neighbourhood import (communicable_matrix, gather_slots, pairwise_distances,
                                               top_k_neighbours)
from corwa_crown.scenarios.robots.system import (RobotTeamConfig, RobotTeamSystem, body_from_wheels,
                                                 load_robots_config, wheel_matrix, wheels_from_body)
from corwa_crown.scenarios.robots.nominal import apf_local, wheel_speeds

ROOT = Path(__file__).resolve().parents[3]
torch.set_num_threads(1)


# -- neighbourhoods ----------------------------------------------------------
def _line(xs):
    """(1, q, 2) positions on the x axis."""
    return torch.tensor([[[float(v), 0.0] for v in xs]], dtype=torch.float64)


def test_top_k_radius_order_and_padding_by_hand():
    # agent 0 at 0; 1 at +1 and 2 at -1 tie; 3 at exactly the radius 2.0; 4 far away
    pos = _line([0.0, 1.0, -1.0, 2.0, 9.0])
    nb = top_k_neighbours(pos, k=3, radius=2.0)
    assert nb.index.shape == (1, 5, 3)
    assert nb.index[0, 0].tolist() == [1, 2, 3]          # tie 1/2 -> lower index first; radius inclusive
    np.testing.assert_allclose(nb.dist[0, 0].numpy(), [1.0, 1.0, 2.0])
    assert nb.index[0, 4].tolist() == [-1, -1, -1]       # nobody within 2 m of agent 4
    assert nb.valid[0, 4].tolist() == [False, False, False]
    assert nb.index[0, 3].tolist() == [1, 0, -1]         # 1 at 1 m, 0 at 2 m, 2 at 3 m is out
    # Top-2 keeps the two nearest
    assert top_k_neighbours(pos, k=2, radius=2.0).index[0, 0].tolist() == [1, 2]
    # just inside / outside the radius
    assert top_k_neighbours(pos, k=3, radius=1.999).index[0, 0].tolist() == [1, 2, -1]


def test_gather_pads_with_the_constant_and_masks_follow_the_slots():
    pos = _line([0.0, 1.0, -1.0, 2.0, 9.0])
    states = torch.cat([pos, torch.arange(5, dtype=torch.float64).reshape(1, 5, 1)], dim=2)  # theta = index
    nb = top_k_neighbours(pos, k=3, radius=2.0)
    pad = [7.0, 8.0, 9.0]
    sl = gather_slots(states, nb, pad)
    assert sl.shape == (1, 5, 3, 3)
    assert sl[0, 0, :, 2].tolist() == [1.0, 2.0, 3.0]     # slot k holds agent index[k]'s state
    assert sl[0, 4].tolist() == [pad] * 3
    assert sl[0, 3, 2].tolist() == pad
    m = nb.slot_mask()
    assert m[0, 3].tolist() == [1.0, 1.0, 0.0]
    A = nb.agent_mask(torch.float64)[0]
    assert A.shape == (5, 5)
    assert torch.all(torch.diagonal(A) == 1)
    assert A[0].tolist() == [1.0, 1.0, 1.0, 1.0, 0.0]
    assert A[4].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0]
    assert A[3].tolist() == [1.0, 1.0, 0.0, 1.0, 0.0]
    # A_i has exactly 1 + (#present slots) ones
    np.testing.assert_array_equal(A.sum(1).numpy(), 1 + nb.valid[0].sum(1).numpy())


def _reference(pos: np.ndarray, k: int, radius: float, comm: np.ndarray):
    """Plain-Python Top-k: sort candidates by (distance, index)."""
    q = pos.shape[0]
    out = []
    for i in range(q):
        cand = []
        for j in range(q):
            d = math.sqrt(sum((pos[i, a] - pos[j, a]) ** 2 for a in range(pos.shape[1])))
            if j != i and comm[i, j] and d <= radius:
                cand.append((d, j))
        cand.sort()
        sel = [j for _, j in cand[:k]]
        out.append(sel + [-1] * (k - len(sel)))
    return out


@pytest.mark.parametrize("k", [1, 2, 3, 6])
def test_top_k_matches_a_plain_reference_with_many_ties(k):
    g = torch.Generator().manual_seed(k)
    # integer grid positions: many exactly equal distances
    pos = torch.randint(-2, 3, (40, 6, 2), generator=g).to(torch.float64)
    comm = torch.rand((6, 6), generator=g) < 0.7
    nb = top_k_neighbours(pos, k=k, radius=2.0, communicable=comm)
    assert nb.index.shape == (40, 6, k)
    for b in range(40):
        assert nb.index[b].tolist() == _reference(pos[b].numpy(), k, 2.0, comm.numpy()), b
    # padded slots come last
    v = nb.valid.to(torch.int64)
    assert torch.all(v[..., 1:] <= v[..., :-1])


def test_communicable_lists_restrict_candidates_and_reject_bad_entries():
    pos = _line([0.0, 0.5, 1.0])
    c = communicable_matrix(3, [[2], [0, 2], [0]])
    nb = top_k_neighbours(pos, k=2, radius=5.0, communicable=c)
    assert nb.index[0, 0].tolist() == [2, -1]            # 1 is nearer but not communicable
    assert nb.index[0, 1].tolist() == [0, 2]
    with pytest.raises(ValueError, match="other agents"):
        communicable_matrix(3, [[0], [], []])
    with pytest.raises(ValueError, match="one communicable list"):
        communicable_matrix(3, [[1]])


def test_pairwise_distances_symmetric_bitwise():
    g = torch.Generator().manual_seed(0)
    d = pairwise_distances(torch.randn((5, 7, 2), generator=g, dtype=torch.float64))
    assert torch.equal(d, d.transpose(1, 2))


# -- dynamics ------------------------------------------------------------------
def _far_apart(sys: RobotTeamSystem, B: int, g: torch.Generator) -> torch.Tensor:
    """(B, q, 3) states with robots 5 m apart (no neighbours, so no interaction drift)."""
    x = torch.zeros((B, sys.q, 3), dtype=torch.float64)
    x[..., 0] = torch.arange(sys.q, dtype=torch.float64) * 5.0
    x[..., 2] = (torch.rand((B, sys.q), generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    return x


def test_wheel_matrix_is_the_papers_J_and_g_rotates_it():
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    J = np.array([[0, c, -c], [-1, s, s], [0.2, 0.2, 0.2]])
    np.testing.assert_allclose(wheel_matrix(0.2), J, atol=1e-15)
    Bw = body_from_wheels(0.02, 0.2)
    np.testing.assert_allclose(Bw, np.linalg.inv(J.T) * 0.02, atol=1e-15)
    np.testing.assert_allclose(wheels_from_body(0.02, 0.2) @ Bw, np.eye(3), atol=1e-12)
    sys = RobotTeamSystem()
    th = torch.tensor([0.0, 0.7, -2.0], dtype=torch.float64)
    x = torch.stack([torch.zeros(3), torch.zeros(3), th], 1).to(torch.float64)
    G = sys.input_matrix(x)
    for k in range(3):
        R = np.array([[math.cos(th[k]), -math.sin(th[k]), 0], [math.sin(th[k]), math.cos(th[k]), 0], [0, 0, 1]])
        np.testing.assert_allclose(G[k].numpy(), R @ Bw, atol=1e-14)
    # equal wheel speeds spin in place: omega = r u / L
    tw = sys.wheel_velocity(x[:1], torch.full((1, 3), 10.0, dtype=torch.float64))
    np.testing.assert_allclose(tw[0].numpy(), [0.0, 0.0, 0.02 * 10 / 0.2], atol=1e-14)


def test_step_shapes_saturation_and_speed_clip():
    sys = make("robots")
    g = torch.Generator().manual_seed(0)
    x = _far_apart(sys, 16, g)
    u = (torch.rand((16, sys.q, 3), generator=g, dtype=torch.float64) - 0.5) * 400  # mostly beyond 40
    xn = sys.step(x, None, u)
    assert xn.shape == (16, sys.q, 3)
    torch.testing.assert_close(xn, sys.step(x, None, torch.clamp(u, -40, 40)), rtol=0, atol=0)
    disp = torch.linalg.norm(xn[..., :2] - x[..., :2], dim=-1) / sys.dt
    assert float(disp.max()) <= sys.cfg.v_max + 1e-12
    # wheel pattern (-40, 40, 40) drives straight at 1.0667 m/s: clipped to exactly v_max
    x1 = _far_apart(sys, 1, g)
    u1 = torch.tensor([-40.0, 40.0, 40.0], dtype=torch.float64).expand(1, sys.q, 3)
    raw = torch.linalg.norm(sys.wheel_velocity(x1, u1)[..., :2], dim=-1)
    assert float(raw.min()) > 1.06
    v = torch.linalg.norm(sys.step(x1, None, u1)[..., :2] - x1[..., :2], dim=-1) / sys.dt
    np.testing.assert_allclose(v.numpy(), sys.cfg.v_max, rtol=1e-12)
    with pytest.raises(ValueError, match="u must be"):
        sys.step(x, None, u[:, :, :2])


def test_control_affine_form_and_generic_step_agree_below_the_clip():
    sys = make("robots")
    ua = sys.affine_wheel_limit()
    assert 37.4 < ua < 37.6  # v_max / max ||(g u)_xy|| = 1 / (1.0667 / 40)
    g = torch.Generator().manual_seed(3)
    B = 64
    # clustered robots so neighbours and the interaction drift are active
    x = torch.randn((B, sys.q, 3), generator=g, dtype=torch.float64)
    u = (torch.rand((B, sys.q, 3), generator=g, dtype=torch.float64) * 2 - 1) * ua
    fast = sys.step(x, None, u)
    generic = InterconnectedSystem.step(sys, x, torch.zeros((B, 0), dtype=torch.float64), u)
    torch.testing.assert_close(fast, generic, rtol=1e-12, atol=1e-12)
    ws = sys.observations(x)
    for i in range(sys.q):
        affine = sys.f(i, x[:, i], ws[i]) + torch.bmm(sys.g(i, x[:, i], ws[i]), u[:, i].unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(affine, fast[:, i], rtol=1e-12, atol=1e-12)
    assert sys.agent_mask(x).shape == (B, sys.q, sys.q)


def test_interaction_drift_by_hand_and_switched_by_the_mask():
    sys = make("robots", interaction_gain=0.5, interaction_eps=0.1)
    x = torch.zeros((1, 4, 3), dtype=torch.float64)
    x[0, :, 0] = torch.tensor([0.0, 1.0, 10.0, 20.0])   # only robots 0 and 1 are neighbours
    u = torch.zeros_like(x)
    xn = sys.step(x, None, u)
    push = 0.5 * 1.0 / (1.0 + 0.1)                        # k (p_i - p_j) / (||p_i - p_j|| + eps)
    np.testing.assert_allclose(xn[0, :, 0].numpy(), [-sys.dt * push, 1 + sys.dt * push, 10.0, 20.0], atol=1e-15)
    np.testing.assert_allclose(xn[0, :, 1:].numpy(), 0.0, atol=1e-15)
    w = sys.observations(x)[0]
    assert w[0, 3 * sys.n_slots:4 * sys.n_slots].tolist() == [1.0, 0.0]
    w_off = w.clone()
    w_off[0, 3 * sys.n_slots] = 0.0                        # mask the neighbour off: no drift
    np.testing.assert_allclose(sys.drift(0, x[:, 0], w_off).numpy(), 0.0, atol=0)


def test_observation_layout_boxes_and_observe_refusal():
    sys = make("robots")
    K = sys.n_slots
    assert sys.obs_dim(0) == 4 * K and sys.obs_dim(1) == 4 * K + 2
    assert len(sys.obs_labels(2)) == sys.obs_dim(2)
    assert [nb.index for nb in sys.neighbours(1)] == [0, 2, 3]
    x = sys.initial_states(32, torch.Generator().manual_seed(0))
    ws = sys.observations(x)
    for i in range(sys.q):
        assert sys.initial_observation_box(i).contains(ws[i].numpy()).all()
        assert sys.observation_box(i).contains(ws[i].numpy()).all()
        np.testing.assert_array_equal(ws[i].numpy(), sys.observe_local(i, x[:, i], x).numpy())
        assert sys.operating_box(i).contains_box(sys.initial_box(i))
        assert sys.goal_box(i).contains(sys.equilibrium(i))[0]
    np.testing.assert_array_equal(ws[2][:, -2:].numpy(), x[:, 0, :2].numpy())  # leader position broadcast
    with pytest.raises(NotImplementedError, match="own state"):
        sys.observe(0, [x[:, 1]])
    # each obstacle lies inside its unsafe box
    ub = sys.unsafe_boxes(0)
    assert len(ub) == 3
    for c, r, b in zip(sys.obstacle_centres, sys.obstacle_radii, ub):
        ang = np.linspace(0, 2 * np.pi, 50)
        rim = np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang), np.zeros(50)], 1)
        assert b.contains(rim, tol=1e-12).all()
    # equilibrium observation: the leader sees followers 1 and 2 (tie at sqrt 2, index order)
    w0 = sys.equilibrium_observation(0)
    np.testing.assert_allclose(w0[:6], [19.0, 1.0, 0.0, 19.0, -1.0, 0.0])


def test_config_yaml_registry_and_field_errors(tmp_path):
    assert "robots" in registered()
    cfg = load_robots_config(str(ROOT / "configs" / "robots.yaml"))
    assert cfg == RobotTeamConfig()   # the shipped file spells out the defaults
    assert isinstance(make("robots", config=cfg), RobotTeamSystem)
    with pytest.raises(ConfigError, match="formation_offsets"):
        make("robots", n_robots=3)
    with pytest.raises(ConfigError, match=r"obstacles\[0\]\.radius"):
        make("robots", obstacles=[{"centre": [1.0, 2.0], "radius": "big"}])
    with pytest.raises(ConfigError, match="radius must be > 0"):
        make("robots", obstacles=[{"centre": [1.0, 2.0], "radius": -1.0}])
    with pytest.raises(ConfigError, match="unknown field"):
        make("robots", wheel_radiuss=0.02)
    p = tmp_path / "bad.yaml"
    p.write_text("system:\n  name: robots\n  nominal: {k_obs: -1.0}\n")
    with pytest.raises(ConfigError, match="bad.yaml: system.*k_obs"):
        load_robots_config(str(p))


# -- nominal APF -----------------------------------------------------------------
def test_apf_wheel_mapping_is_exact_inside_limits_and_scaled_outside():
    sys = make("robots")
    th = torch.tensor([0.3, -1.0], dtype=torch.float64)
    tw = torch.tensor([[0.2, -0.1, 0.05], [3.0, 0.0, 0.0]], dtype=torch.float64)
    u = wheel_speeds(sys, th, tw)
    x = torch.stack([torch.zeros(2), torch.zeros(2), th], 1).to(torch.float64)
    got = sys.wheel_velocity(x, u)
    torch.testing.assert_close(got[0], tw[0], rtol=1e-12, atol=1e-12)      # reachable: exact
    assert float(u[1].abs().max()) == pytest.approx(40.0)                  # too fast: scaled to the limit
    d = got[1, :2] / torch.linalg.norm(got[1, :2])
    torch.testing.assert_close(d, torch.tensor([1.0, 0.0], dtype=torch.float64), rtol=0, atol=1e-12)


def test_apf_team_reaches_the_target_without_collisions():
    from corwa_crown.scenarios.robots.metrics import robot_metrics, simulate
    sys = make("robots")
    r = simulate(sys, batch=3, seed=1)                       # 600 steps, nominal start + 2 random starts
    assert r.states.shape == (3, 601, 4, 3)
    assert np.abs(r.u).max() <= 40.0
    m = robot_metrics(sys, r)
    assert m.leader_reached.all(), m.leader_final_distance
    assert (m.min_obstacle_distance > 0.3).all(), m.min_obstacle_distance
    assert (m.min_inter_agent_distance > sys.cfg.nominal.d_agent).all(), m.min_inter_agent_distance
    assert (m.final_formation_error < 0.5).all(), m.final_formation_error
    assert 0.5 < m.summary()["mean_speed"] <= sys.cfg.v_max + 0.1
    # the same law through nominal_local on y = (x_i, w_i)
    x = torch.as_tensor(r.states[:, 123], dtype=torch.float64)
    ws = sys.observations(x)
    for i in range(sys.q):
        torch.testing.assert_close(apf_local(sys, i, torch.cat([x[:, i], ws[i]], 1)),
                                   torch.as_tensor(r.u[:, 123, i]), rtol=1e-12, atol=1e-12)


def test_formation_is_an_equilibrium_of_the_apf_loop():
    sys = make("robots")
    x = torch.as_tensor(sys.equilibrium_state(), dtype=torch.float64).unsqueeze(0)
    xn = sys.step(x, None, sys.nominal_control(x))
    torch.testing.assert_close(xn, x, rtol=0, atol=1e-12)   # drift compensation cancels f_i exactly


def test_metrics_and_plot_on_a_hand_made_rollout(tmp_path):
    from corwa_crown.scenarios.robots.metrics import RobotRollout, plot_robots, robot_metrics
    sys = make("robots")
    eq = sys.equilibrium_state()
    st = np.repeat(eq[None, None], 3, axis=1)               # (1, 3, q, 3): parked at the formation
    st[0, 0, 0, 0] = 15.0                                   # leader starts 5 m short of the target
    r = RobotRollout(states=st, u=np.zeros((1, 2, 4, 3)), dt=0.05)
    m = robot_metrics(sys, r)
    assert m.leader_reached[0] and m.reach_step[0] == 1
    assert m.final_formation_error[0] == pytest.approx(0.0, abs=1e-12)
    assert m.mean_speed[0] == pytest.approx(5.0 / 0.05 / (2 * 4))
    # nearest approach: the leader at (15, 0) to obstacle 3 at (14, 1), radius 1.1
    assert m.min_obstacle_distance[0] == pytest.approx(math.sqrt(2) - 1.1)
    assert m.min_inter_agent_distance[0] == pytest.approx(math.sqrt(2))
    out = plot_robots(sys, r, tmp_path / "team.png")
    assert out.stat().st_size > 10_000


# -- encoders over neighbour slots ---------------------------------------------------
from corwa_crown.nets.encoders import ENCODERS, SlotLayout, make_encoder  # noqa: E402

LAYOUT = SlotLayout(self_dim=3, slot_dim=3, n_slots=3, ctx_dim=2)


def _slot_inputs(n: int, seed: int, masks=None) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    y = torch.randn((n, LAYOUT.in_dim), generator=g)
    m = (torch.rand((n, LAYOUT.n_slots), generator=g) < 0.6).float() if masks is None else \
        torch.as_tensor(masks, dtype=torch.float32).expand(n, LAYOUT.n_slots)
    a = LAYOUT.self_dim + LAYOUT.n_slots * LAYOUT.slot_dim
    y[:, a:a + LAYOUT.n_slots] = m
    return y


def _enc(name: str, seed: int = 0):
    torch.manual_seed(seed)
    enc = make_encoder(name, LAYOUT, 4, hidden=(16, 16))
    enc.requires_grad_(False)
    return enc


@pytest.mark.parametrize("name", ["deepsets", "gnn"])
def test_set_encoders_are_invariant_to_slot_order(name):
    enc = _enc(name)
    y = _slot_inputs(64, 1)
    out = enc(y)
    assert out.shape == (64, 4)
    for perm in itertools.permutations(range(LAYOUT.n_slots)):
        torch.testing.assert_close(enc(LAYOUT.permute(y, perm)), out, rtol=1e-5, atol=1e-5)


def test_mlp_encoder_depends_on_slot_order_so_the_invariance_test_can_fail():
    enc = _enc("mlp")
    y = _slot_inputs(64, 1, masks=[1.0, 1.0, 1.0])
    diff = (enc(LAYOUT.permute(y, [1, 0, 2])) - enc(y)).abs().max()
    assert float(diff) > 1e-3


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_padded_slot_content_is_ignored(name):
    enc = _enc(name)
    y = _slot_inputs(32, 2, masks=[1.0, 0.0, 1.0])
    z = y.clone()
    z[:, LAYOUT.self_dim + 3:LAYOUT.self_dim + 6] = 100.0 * torch.randn(32, 3)   # slot 1 is padding
    torch.testing.assert_close(enc(z), enc(y), rtol=1e-5, atol=1e-5)
    w = y.clone()
    w[:, LAYOUT.self_dim:LAYOUT.self_dim + 3] += 1.0                            # slot 0 is real
    assert float((enc(w) - enc(y)).abs().max()) > 1e-4


def test_encoder_registry_and_robot_layout():
    sys = make("robots")
    lay = SlotLayout(3, 3, sys.n_slots, 2)
    assert lay.in_dim == 3 + sys.obs_dim(1)
    x = sys.initial_states(8, torch.Generator().manual_seed(0))
    y = torch.cat([x[:, 1], sys.observations(x)[1]], 1).float()
    torch.testing.assert_close(lay.masks(y), torch.ones(8, sys.n_slots))          # formation: 2 neighbours
    torch.testing.assert_close(lay.ctx(y), x[:, 0, :2].float())
    for name in ENCODERS:
        assert make_encoder(name, lay, 3)(y).shape == (8, 3)
    with pytest.raises(KeyError, match="unknown encoder"):
        make_encoder("transformer", lay, 3)
    with pytest.raises(ValueError, match="rounds"):
        make_encoder("gnn", lay, 3, rounds=3)


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_crown_bounds_of_encoders_are_sound_with_a_fixed_mask(name):
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    enc = _enc(name).eval()
    mask = [1.0, 0.0, 1.0]
    centre = _slot_inputs(1, 3, masks=mask)[0]
    half = torch.full_like(centre, 0.3)
    a = LAYOUT.self_dim + LAYOUT.n_slots * LAYOUT.slot_dim
    half[a:a + LAYOUT.n_slots] = 0.0                                           # the mask is a constant
    lo, hi = (centre - half).unsqueeze(0), (centre + half).unsqueeze(0)
    bd = CrownBounder(enc, LAYOUT.in_dim)
    C = torch.cat([torch.eye(4), -torch.eye(4)]).unsqueeze(0)
    lb = bd.bound(lo, hi, C=C, method="crown").lower[0]
    g = torch.Generator().manual_seed(0)
    pts = lo + (hi - lo) * torch.rand((4000, LAYOUT.in_dim), generator=g)
    with torch.no_grad():
        out = enc(pts)
    assert torch.all(out.min(0).values >= lb[:4] - 1e-5)
    assert torch.all(out.max(0).values <= -lb[4:] + 1e-5)
    assert torch.all(-lb[4:] - lb[:4] < 10.0)                                   # finite, not vacuous


# -- learned surrogate dynamics ---------------------------------------------------------
from corwa_crown.train.surrogate import (SurrogateDynamics, affine_rhs, estimate_lipschitz, fit_surrogate,  # noqa: E402
                                         grid_points, robot_transitions, robot_true_fg, surrogate_error_on_grid)


def _local_boxes(sys: RobotTeamSystem, i: int):
    """A small (z, u) box around the formation 10 m before the target (masks fixed at 1)."""
    x0 = torch.as_tensor(sys.equilibrium_state()).unsqueeze(0)
    x0[0, :, 0] -= 10.0
    zc = torch.cat([x0[:, i], sys.observations(x0)[i]], 1)[0].numpy()
    half = np.concatenate([[0.2, 0.2, 0.3], np.tile([0.2, 0.2, 0.3], sys.n_slots), np.zeros(sys.n_slots),
                           [0.2, 0.2]])
    ua = sys.affine_wheel_limit()
    ppd = [2 if h > 0 else 1 for h in half] + [3, 3, 3]
    return Box(zc - half, zc + half), Box(np.full(3, -ua), np.full(3, ua)), ppd


def test_grid_error_is_zero_for_the_true_model_and_exact_for_a_known_offset():
    sys = make("robots")
    fg = robot_true_fg(sys, 1)
    zb, ub, ppd = _local_boxes(sys, 1)
    F = affine_rhs(fg)
    ge = surrogate_error_on_grid(F, F, zb, ub, ppd)
    assert ge.eps_hat == 0.0 and np.all(ge.eps_hat_per_dim == 0.0) and not ge.is_bound
    assert ge.n_points == int(np.prod(ppd))
    c = torch.tensor([0.03, -0.04, 0.0], dtype=torch.float64)
    off = surrogate_error_on_grid(F, lambda z, u: F(z, u) + c, zb, ub, ppd)
    assert off.eps_hat == pytest.approx(0.05, abs=1e-12)
    np.testing.assert_allclose(off.eps_hat_per_dim, [0.03, 0.04, 0.0], atol=1e-12)
    # an error confined to one corner of the (z, u) box is found there
    corner = torch.as_tensor(np.concatenate([zb.hi, ub.hi]))
    bump = lambda z, u: F(z, u) + (torch.all(torch.cat([z, u], 1) >= corner - 1e-9, 1, keepdim=True)  # noqa: E731
                                   .to(z.dtype) * 0.7)
    ce = surrogate_error_on_grid(F, bump, zb, ub, ppd)
    assert ce.eps_hat == pytest.approx(0.7 * math.sqrt(3), abs=1e-12)
    np.testing.assert_allclose(ce.worst, corner.numpy())


def test_grid_points_layout_and_size_guard():
    b = Box(np.array([0.0, -1.0, 5.0]), np.array([1.0, 1.0, 5.0]))
    p = grid_points(b, [2, 3, 1])
    assert p.shape == (6, 3)
    assert sorted(set(p[:, 0].tolist())) == [0.0, 1.0] and sorted(set(p[:, 1].tolist())) == [-1.0, 0.0, 1.0]
    assert set(p[:, 2].tolist()) == {5.0}
    F = lambda z, u: z  # noqa: E731
    with pytest.raises(ValueError, match="max_points"):
        surrogate_error_on_grid(F, F, Box(np.zeros(10), np.ones(10)), Box(np.zeros(1), np.ones(1)), 10,
                                max_points=1000)


def test_sampled_lipschitz_of_a_linear_map_is_its_spectral_norm():
    g = torch.Generator().manual_seed(0)
    A = torch.randn((3, 4), generator=g, dtype=torch.float64)
    Bm = torch.randn((3, 2), generator=g, dtype=torch.float64)
    F = lambda z, u: z @ A.T + u @ Bm.T  # noqa: E731
    zb, ub = Box(-np.ones(4), np.ones(4)), Box(-2 * np.ones(2), 2 * np.ones(2))
    est = estimate_lipschitz(F, zb, ub, n=500)
    true = float(torch.linalg.matrix_norm(torch.cat([A, Bm], 1), ord=2))
    assert est.lipschitz == pytest.approx(true, rel=1e-9) and not est.is_bound
    # a pure finite-difference estimate can only under-estimate the constant
    corners = grid_points(Box.product([zb, ub]), 2)
    sup = float(torch.linalg.norm(F(corners[:, :4], corners[:, 4:]), dim=1).max())
    assert est.magnitude <= sup + 1e-12


def test_surrogate_fitted_on_robot_transitions_beats_the_zero_model():
    sys = make("robots")
    z, u, xd = robot_transitions(sys, 1, n_runs=2, stride=4, seed=0)
    assert z.shape[1] == 3 + sys.obs_dim(1) and u.shape[1] == 3 and xd.shape[1] == 3
    # the transitions are exactly control-affine (wheels below the speed-clip bound)
    torch.testing.assert_close(xd, affine_rhs(robot_true_fg(sys, 1))(z, u), rtol=1e-9, atol=1e-9)
    model, rep = fit_surrogate(z, u, xd, hidden=(32, 32), steps=400, seed=0)
    assert isinstance(model, SurrogateDynamics)
    assert rep.val_mse < 0.1 * float(xd.var(0).mean())
    zb, ub, ppd = _local_boxes(sys, 1)
    F = affine_rhs(robot_true_fg(sys, 1))
    fitted = surrogate_error_on_grid(F, model, zb, ub, ppd)
    zero = surrogate_error_on_grid(F, lambda z_, u_: torch.zeros_like(z_[:, :3]), zb, ub, ppd)
    assert 0.0 < fitted.eps_hat < 0.5 * zero.eps_hat
    xn = model.euler_step(z[:5, :3].float(), z[:5].float(), u[:5].float(), sys.dt)
    assert xn.shape == (5, 3)


def test_imitation_policy_is_bounded_and_learns_the_apf_law():
    from corwa_crown.scenarios.robots.nominal import fit_apf_policy, visited_observations
    sys = make("robots")
    data = visited_observations(sys, 2, n_runs=2, stride=6, seed=0)
    pol, mse = fit_apf_policy(sys, 2, hidden=(32, 32), steps=600, lr=1e-2, data=data, seed=0)
    target = apf_local(sys, 2, data)
    assert mse < 0.25 * float(torch.mean(target ** 2))          # far better than u = 0
    with torch.no_grad():
        far = pol(1e3 * torch.randn((64, data.shape[1])))
    assert float(far.abs().max()) <= sys.cfg.u_max


def test_dagger_team_fit_returns_bounded_policies_for_every_robot():
    from corwa_crown.scenarios.robots.nominal import fit_apf_team, policies_controller, visited_states
    sys = make("robots", n_steps=60)
    xs = visited_states(sys, None, n_runs=2, stride=10, seed=0)
    assert xs.shape == (12, sys.q, 3)
    pols, mses = fit_apf_team(sys, rounds=2, n_runs=1, hidden=(8, 8), steps=30, batch=64)
    assert len(pols) == sys.q and len(mses) == sys.q and all(np.isfinite(mses))
    with torch.no_grad():
        u = policies_controller(sys, pols)(xs)
    assert u.shape == xs.shape and float(u.abs().max()) <= sys.cfg.u_max
    with pytest.raises(ValueError, match="rounds"):
        fit_apf_team(sys, rounds=0)
