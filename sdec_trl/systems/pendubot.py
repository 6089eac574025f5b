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

D1, D2, D3, D4, D5 = 0.089252, 0.027630, 0.023502, 0.011204, 0.002938
GRAVITY = 9.8
TORQUE_SCALE = 0.5
DT = 0.05
SUBSTEPS = 4


def _derivative(x, tau):
    th1, th2, dth1, dth2 = x.unbind(-1)
    c2, s2 = torch.cos(th2), torch.sin(th2)
    m11 = D1 + D2 + 2.0 * D3 * c2
    m12 = D2 + D3 * c2
    m22 = D2
    # C(q, q_dot) q_dot
    h1 = -D3 * s2 * dth2 * dth1 - D3 * s2 * (dth1 + dth2) * dth2
    h2 = D3 * s2 * dth1 * dth1
    g1 = D4 * GRAVITY * torch.cos(th1) + D5 * GRAVITY * torch.cos(th1 + th2)
    g2 = D5 * GRAVITY * torch.cos(th1 + th2)
    rhs1 = tau - h1 - g1
    rhs2 = -h2 - g2
    det = m11 * m22 - m12 * m12
    ddth1 = (m22 * rhs1 - m12 * rhs2) / det
    ddth2 = (-m12 * rhs1 + m11 * rhs2) / det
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


def make_pendubot(sigma: float = 0.0, terminate: bool = False) -> ControlSystem:
    """The pendubot balance task with noise ``sigma * dt`` on both joint velocities.

    Args:
        sigma: noise level (``std = sigma * dt``).
        terminate: end episodes when ``theta1`` leaves ``[0, pi]`` (optional, for training).
    """
    return ControlSystem(
        name="pendubot",
        description="pendubot balance about the upright equilibrium",
        state_dim=4,
        action_dim=1,
        dynamics=dynamics,
        reward=reward,
        observe=observe,
        sample_initial_state=sample_initial_state,
        action_low=[-1.0],
        action_high=[1.0],
        noise_std=[0.0, 0.0, sigma * DT, sigma * DT],
        horizon=200,
        dt=DT,
        gamma=0.99,
        termination=failed if terminate else None,
        observation_low=[-1.0, -1.0, -1.0, -1.0, -5.0, -5.0],
        observation_high=[1.0, 1.0, 1.0, 1.0, 5.0, 5.0],
        target_state=[math.pi / 2, 0.0, 0.0, 0.0],
        target_action=[0.0],
        angle_coordinates=[0, 1],
    )
