"""Pendubot balance (``pendubot``): a two-link arm actuated at the shoulder only.

See docs/systems.md. State ``[theta1, theta2, theta1_dot, theta2_dot]``; ``theta1`` is link
1's absolute angle from the horizontal (upright at ``pi/2``), ``theta2`` the relative angle of
link 2. ``M(q) q_ddot + C(q, q_dot) q_dot + G(q) = [tau, 0]``, integrated with RK4 sub-steps.
"""

from __future__ import annotations

import math

import torch

from sdec_trl.systems._math import rk4, wrap_angle
from sdec_trl.systems.base import ControlSystem
from sdec_trl.systems.reflection import Reflection

D1, D2, D3, D4, D5 = 0.089252, 0.027630, 0.023502, 0.011204, 0.002938
GRAVITY = 9.8
TORQUE_SCALE = 0.5
DT = 0.05
SUBSTEPS = 4


def _derivative(x, tau):
    """``[q_dot, M(q)^-1 ([tau, 0] - C(q, q_dot) q_dot - G(q))]``, the 2x2 inverse in closed form.

    With ``c2 = cos(theta2)``: ``M = [[D1 + D2 + 2 D3 c2, D2 + D3 c2], [D2 + D3 c2, D2]]``,
    ``det M = D1 D2 - D3^2 c2^2`` (> 0), ``C q_dot = D3 sin(theta2) [-theta2_dot (2 theta1_dot +
    theta2_dot), theta1_dot^2]``. Written with few operations (in place where a temporary is
    not reused): the RK4 step evaluates this 16 times, and in eager mode each operation costs
    about the same at the batch sizes of training (tests/test_systems.py checks it against
    ``torch.linalg.solve`` on the textbook ``M``, ``C`` and ``G``).
    """
    th1, th2, dth1, dth2 = x.unbind(-1)
    c2 = torch.cos(th2)
    d3s2 = torch.sin(th2).mul_(D3)
    g2 = torch.cos(th1 + th2).mul_(D5 * GRAVITY)
    # rhs = [tau, 0] - C q_dot - G
    rhs1 = (2.0 * dth1).add_(dth2).mul_(dth2).mul_(d3s2).add_(tau).sub_(g2)
    rhs1 = rhs1.sub_(torch.cos(th1).mul_(D4 * GRAVITY))
    rhs2 = (dth1 * dth1).mul_(d3s2).add_(g2).neg_()
    m12 = (D3 * c2).add_(D2)
    inv_det = (c2 * c2).mul_(-D3 * D3).add_(D1 * D2).reciprocal_()
    ddth1 = torch.addcmul(D2 * rhs1, m12, rhs2, value=-1.0).mul_(inv_det)
    m11 = (2.0 * m12).add_(D1 - D2)
    ddth2 = torch.addcmul(m11.mul_(rhs2), m12, rhs1, value=-1.0).mul_(inv_det)
    return torch.stack([dth1, dth2, ddth1, ddth2], -1)


def dynamics(state, action):
    tau = TORQUE_SCALE * action[..., 0]
    nxt = rk4(_derivative, state, tau, DT, SUBSTEPS)
    th1, th2, dth1, dth2 = nxt.unbind(-1)
    return torch.stack([wrap_angle(th1), wrap_angle(th2), dth1, dth2], -1)


def mechanical_energy(state):
    """Kinetic plus potential energy ``q_dot^T M q_dot / 2 + V(q)`` (``G = dV/dq``)."""
    th1, th2, dth1, dth2 = state.unbind(-1)
    c2 = torch.cos(th2)
    m11 = D1 + D2 + 2.0 * D3 * c2
    m12 = D2 + D3 * c2
    kinetic = 0.5 * (m11 * dth1**2 + 2.0 * m12 * dth1 * dth2 + D2 * dth2**2)
    potential = D4 * GRAVITY * torch.sin(th1) + D5 * GRAVITY * torch.sin(th1 + th2)
    return kinetic + potential


def reward(state, action):
    th1, th2, dth1, dth2 = state.unbind(-1)
    a = action[..., 0]
    cost = (
        (torch.sin(th1) - 1.0) ** 2
        + torch.cos(th1) ** 2
        + dth1**2
        + 0.01 * torch.sin(th2) ** 2
        + 0.01 * (torch.cos(th2) - 1.0) ** 2
        + 0.01 * dth2**2
        + 0.01 * a**2
    )
    return -cost


def observe(state):
    th1, th2, dth1, dth2 = state.unbind(-1)
    return torch.stack(
        [torch.cos(th1), torch.sin(th1), torch.cos(th2), torch.sin(th2), dth1, dth2], -1
    )


def sample_initial_state(batch_size, generator):
    x = 0.1 * torch.randn(batch_size, 4, generator=generator, device=generator.device)
    offset = torch.tensor([math.pi / 2, 0.0, 0.0, 0.0], device=generator.device)
    return x + offset


def failed(state):
    th1 = state[..., 0]
    return (th1 < 0.0) | (th1 > math.pi)


def make_pendubot(
    sigma: float = 0.0, terminate: bool = False, failure_reward: float | None = None
) -> ControlSystem:
    """The pendubot balance task with noise ``sigma * dt`` on both joint velocities.

    Args:
        sigma: noise level (``std = sigma * dt``).
        terminate: end episodes when ``theta1`` leaves ``[0, pi]`` (optional, for training).
        failure_reward: with ``terminate``, the reward of a failed step (None: its own reward,
            so a failure ends the costs: the training problem's optimum is then to fail fast).
    """
    if failure_reward is not None and not terminate:
        raise ValueError(f"failure_reward={failure_reward!r} needs terminate=True.")
    return ControlSystem(
        name="pendubot",
        description="pendubot balance about the upright equilibrium",
        state_dim=4,
        action_dim=1,
        dynamics=dynamics,
        reward=reward,
        reward_max=0.0,  # a cost: every reward is <= 0
        observe=observe,
        sample_initial_state=sample_initial_state,
        action_low=[-1.0],
        action_high=[1.0],
        noise_std=[0.0, 0.0, sigma * DT, sigma * DT],
        horizon=200,
        dt=DT,
        gamma=0.99,
        termination=failed if terminate else None,
        termination_reward=failure_reward,
        observation_low=[-1.0, -1.0, -1.0, -1.0, -5.0, -5.0],
        observation_high=[1.0, 1.0, 1.0, 1.0, 5.0, 5.0],
        target_state=[math.pi / 2, 0.0, 0.0, 0.0],
        target_action=[0.0],
        angle_coordinates=[0, 1],
        # the mirror image about the vertical: theta1 -> pi - theta1, the rest and the torque
        # negated
        reflection=Reflection(
            state_signs=[-1, -1, -1, -1],
            state_offset=[math.pi, 0.0, 0.0, 0.0],
            observation_signs=[-1, 1, 1, -1, -1, -1],
            action_signs=[-1],
        ),
    )
