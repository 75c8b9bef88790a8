"""The batched team controller (policy.team_wheels, used by nominal.policies_controller when the
policies share one core) is the same function as calling each robot's policy, in float64, for
the 4- and the 16-robot team, every encoder, the leader's gated scale included."""
from __future__ import annotations

import pytest
import torch

from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
from corwa_crown.scenarios.robots.demo import sixteen_robot_config
from corwa_crown.scenarios.robots.nominal import policies_controller
from corwa_crown.scenarios.robots.policy import team_policies
from corwa_crown.scenarios.robots.system import RobotTeamSystem

torch.set_num_threads(1)


@pytest.mark.parametrize("encoder", ["mlp", "deepsets", "gnn"])
@pytest.mark.parametrize("n", [4, 16])
def test_batched_team_controller_equals_per_robot_calls(encoder, n):
    base = RobotTeamSystem()
    system = base if n == 4 else RobotTeamSystem(sixteen_robot_config(base.cfg))
    cert = RobotCertificate(system, RobotCertConfig(), encoder=encoder, seed=4).double()
    pols = team_policies(system, cert.core, cert.cfg)
    g = torch.Generator().manual_seed(0)
    x = system.initial_states(64, g).double()
    # spread the team over the field (obstacle pushes, gate region Q, crowded neighbourhoods)
    x[..., 0] += torch.rand(64, 1, generator=g, dtype=torch.float64) * 20.0
    x[..., :2] += (torch.rand(64, system.q, 2, generator=g, dtype=torch.float64) - 0.5) * 1.5
    with torch.no_grad():
        u = policies_controller(system, pols)(x)
        ws = system.observations(x)
        ref = torch.stack([p(torch.cat([x[:, i], ws[i]], 1)) for i, p in enumerate(pols)], 1)
    assert u.shape == (64, system.q, 3)
    torch.testing.assert_close(u, ref, rtol=0, atol=1e-10)
    assert float(u.abs().max()) > 1.0
