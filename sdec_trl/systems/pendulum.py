"""Pendulum swing-up (``pendulum``): gymnasium's ``Pendulum-v1`` with additive Gaussian noise.

See docs/systems.md. State ``[theta, theta_dot]`` with ``theta = 0`` upright; the angle is
not wrapped in the state (as in gymnasium), only in the reward.
"""

from __future__ import annotations

import math

import torch

from sdec_trl.systems._math import wrap_angle
from sdec_trl.systems.base import ControlSystem
from sdec_trl.systems.reflection import Reflection

DT = 0.05
MAX_SPEED = 8.0
MAX_TORQUE = 2.0
G_OVER_L = 15.0  # 3 g / (2 l) with g = 10, l = 1
INV_INERTIA = 3.0  # 3 / (m l^2) with m = l = 1


def dynamics(state, action):
    theta, theta_dot = state.unbind(-1)
    u = action[..., 0]
    theta_dot = torch.clamp(
        theta_dot + (G_OVER_L * torch.sin(theta) + INV_INERTIA * u) * DT, -MAX_SPEED, MAX_SPEED
    )
    return torch.stack([theta + theta_dot * DT, theta_dot], -1)


def reward(state, action):
    theta, theta_dot = state.unbind(-1)
    u = action[..., 0]
    return -(wrap_angle(theta) ** 2 + 0.1 * theta_dot**2 + 0.001 * u**2)


def observe(state):
    theta, theta_dot = state.unbind(-1)
    return torch.stack([torch.cos(theta), torch.sin(theta), theta_dot], -1)


def sample_initial_state(batch_size, generator):
    high = torch.tensor([math.pi, 1.0], device=generator.device)
    u = torch.rand(batch_size, 2, generator=generator, device=generator.device)
    return (2.0 * u - 1.0) * high


#: the mirror image: theta -> -theta, theta_dot -> -theta_dot, u -> -u (docs/systems.md)
REFLECTION = Reflection(state_signs=[-1, -1], observation_signs=[1, -1, -1], action_signs=[-1])


def make_pendulum(sigma: float = 0.0) -> ControlSystem:
    """The pendulum swing-up with noise ``sigma * dt`` on ``theta_dot``."""
    return ControlSystem(
        name="pendulum",
        description="pendulum swing-up (gymnasium Pendulum-v1 dynamics, reward and start)",
        state_dim=2,
        action_dim=1,
        dynamics=dynamics,
        reward=reward,
        reward_max=0.0,  # a cost: every reward is <= 0
        observe=observe,
        sample_initial_state=sample_initial_state,
        action_low=[-MAX_TORQUE],
        action_high=[MAX_TORQUE],
        noise_std=[0.0, sigma * DT],
        horizon=200,
        dt=DT,
        gamma=0.99,
        observation_low=[-1.0, -1.0, -MAX_SPEED],
        observation_high=[1.0, 1.0, MAX_SPEED],
        target_state=[0.0, 0.0],
        target_action=[0.0],
        angle_coordinates=[0],
        reflection=REFLECTION,
    )
