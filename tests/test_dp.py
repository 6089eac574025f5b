"""The grid dynamic programming reference: against a brute-force backup, and its policy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sdec_trl import evaluate_policy, make_system
from sdec_trl.baselines import make_controller
from sdec_trl.baselines.dp import GridDynamicProgramming


def _brute_force_values(system, low, high, grid, actions, nodes, horizon):
    """Backward induction with explicit loops and hand-written bilinear interpolation."""
    n0, n1 = grid
    th = [low[0] + (high[0] - low[0]) * i / n0 for i in range(n0)]  # periodic
    om = [low[1] + (high[1] - low[1]) * j / (n1 - 1) for j in range(n1)]
    acts = [
        float(system.action_low[0])
        + (float(system.action_high[0]) - float(system.action_low[0])) * k / (actions - 1)
        for k in range(actions)
    ]
    x, w = np.polynomial.hermite_e.hermegauss(nodes)
    w = w / w.sum()
    std = float(system.noise_std[1])

    def interp(V, t, o):
        u = (t - low[0]) / (high[0] - low[0]) * n0
        i0 = math.floor(u)
        fa = u - i0
        i0, i1 = i0 % n0, (i0 + 1) % n0
        v = min(max((o - low[1]) / (high[1] - low[1]) * (n1 - 1), 0.0), n1 - 1)
        j0 = min(math.floor(v), n1 - 2)
        fb = v - j0
        return (
            (1 - fa) * (1 - fb) * V[i0][j0]
            + (1 - fa) * fb * V[i0][j0 + 1]
            + fa * (1 - fb) * V[i1][j0]
            + fa * fb * V[i1][j0 + 1]
        )

    V = [[0.0] * n1 for _ in range(n0)]
    for _ in range(horizon):
        new = [[0.0] * n1 for _ in range(n0)]
        for i in range(n0):
            for j in range(n1):
                best = -math.inf
                for a in acts:
                    s = torch.tensor([[th[i], om[j]]])
                    u = torch.tensor([[a]])
                    nxt = system.dynamics(s, u)[0].double().tolist()
                    q = float(system.reward(s, u))
                    for node, weight in zip(x, w):
                        q += weight * interp(V, nxt[0], nxt[1] + std * node)
                    best = max(best, q)
                new[i][j] = best
        V = new
    return torch.tensor(V, dtype=torch.float64)


def test_backward_induction_matches_a_brute_force_computation():
    system = make_system("pendulum", 1.0)
    low, high = [-math.pi, -8.0], [math.pi, 8.0]
    dp = GridDynamicProgramming(
        system, state_low=low, state_high=high, grid=(6, 5), actions=3, quadrature=3, horizon=3
    )
    expected = _brute_force_values(system, low, high, (6, 5), 3, 3, 3)
    torch.testing.assert_close(dp.values[0], expected, atol=1e-4, rtol=1e-5)
    assert torch.equal(dp.values[-1], torch.zeros(6, 5, dtype=torch.float64))


def test_value_iteration_reaches_the_discounted_fixed_point():
    system = make_system("pendulum")
    dp = GridDynamicProgramming(
        system,
        state_low=[-math.pi, -8.0],
        state_high=[math.pi, 8.0],
        grid=(21, 21),
        actions=5,
        discount=0.9,
        stationary=True,
        tol=1e-10,
    )
    V = dp.values[0].reshape(-1)
    mesh = torch.stack(torch.meshgrid(*dp.axes, indexing="ij"), -1).reshape(-1, 2)
    reward, index, weight = dp._bracket_parts(mesh)
    backup = (reward + 0.9 * (V[index] * weight).sum(-1)).amax(-1)
    torch.testing.assert_close(backup, V, atol=1e-8, rtol=0)
    # with stationary=True the policy ignores the step
    s = torch.tensor([[0.3, 0.5], [2.0, -1.0]])
    a0 = dp(s, torch.zeros(2, 1, dtype=torch.int64))
    a9 = dp(s, torch.full((2, 1), 150, dtype=torch.int64))
    assert torch.equal(a0, a9)


def test_the_dp_controller_swings_the_pendulum_up_near_the_optimum():
    # 10 protocol starts; a moderate grid. The energy controller scores about -158 over 50.
    system = make_system("pendulum")
    dp = make_controller("dp", system, grid=(121, 121), actions=21)
    result = evaluate_policy(dp, system, num_episodes=10)
    energy = evaluate_policy(make_controller("energy", system), system, num_episodes=10)
    assert result.mean > energy.mean - 2.0
    assert result.mean > -200.0


def test_the_dp_controller_refuses_what_it_cannot_grid():
    with pytest.raises(ValueError, match="2-D state and a 1-D action"):
        GridDynamicProgramming(make_system("pendubot"))
    system = make_system("pendulum")
    with pytest.raises(ValueError, match="give its grid range"):
        GridDynamicProgramming(system, grid=(5, 5), actions=3, horizon=2)
    with pytest.raises(ValueError, match="discount < 1"):
        GridDynamicProgramming(system, state_low=[-3, -8], state_high=[3, 8], stationary=True)
