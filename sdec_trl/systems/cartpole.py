"""Cart-pole swing-up (``cartpole``) on a track of half-length 2.4.

See docs/systems.md. State ``[pos, vel, theta, theta_dot]``, ``theta = 0`` hangs down,
upright is ``theta = pi``. Explicit Euler with ``dt = 0.02``; leaving the track ends the episode
with a reward of -1000 for that step, in training and in evaluation.
"""

from __future__ import annotations

import math

import torch

from sdec_trl.systems.base import ControlSystem
from sdec_trl.systems.reflection import Reflection

GRAVITY = 10.0
CART_MASS = 0.5
POLE_MASS = 0.2
FRICTION = 0.1
INERTIA = 0.006
LENGTH = 0.3
FORCE_SCALE = 0.4
DT = 0.02
TRACK = 2.4
FAILURE_REWARD = -1000.0


def accelerations(state, force):
    """``(pos_ddot, theta_ddot)`` of the cart-pole under the cart force ``force``."""
    _, vel, theta, theta_dot = state.unbind(-1)
    sin, cos = torch.sin(theta), torch.cos(theta)
    ml = POLE_MASS * LENGTH
    a11 = CART_MASS + POLE_MASS
    a22 = INERTIA + POLE_MASS * LENGTH**2
    a12 = ml * cos
    det = INERTIA * (CART_MASS + POLE_MASS) + POLE_MASS * LENGTH**2 * CART_MASS + ml**2 * sin**2
    b1 = ml * theta_dot**2 * sin - FRICTION * vel + force
    b2 = -ml * GRAVITY * sin
    pos_ddot = (a22 * b1 - a12 * b2) / det
    theta_ddot = (-a12 * b1 + a11 * b2) / det
    return pos_ddot, theta_ddot


def dynamics(state, action):
    pos, vel, theta, theta_dot = state.unbind(-1)
    pos_ddot, theta_ddot = accelerations(state, FORCE_SCALE * action[..., 0])
    return torch.stack(
        [pos + vel * DT, vel + pos_ddot * DT, theta + theta_dot * DT, theta_dot + theta_ddot * DT],
        -1,
    )


def reward(state, action):
    theta = state[..., 2]
    return -((torch.remainder(theta, 2 * math.pi) - math.pi) ** 2)


def observe(state):
    pos, vel, theta, theta_dot = state.unbind(-1)
    return torch.stack([pos, vel, torch.cos(theta), torch.sin(theta), theta_dot], -1)


def sample_initial_state(batch_size, generator):
    u = torch.rand(batch_size, 4, generator=generator, device=generator.device)
    x = 0.1 * u - 0.05
    theta = math.pi * u[:, 2]
    return torch.stack([x[:, 0], x[:, 1], theta, x[:, 3]], -1)


def off_track(state):
    return state[..., 0].abs() > TRACK


def make_cartpole(sigma: float = 0.0) -> ControlSystem:
    """The cart-pole swing-up with noise ``sigma * dt`` on ``theta_dot``."""
    return ControlSystem(
        name="cartpole",
        description="cart-pole swing-up on a track |pos| <= 2.4",
        state_dim=4,
        action_dim=1,
        dynamics=dynamics,
        reward=reward,
        reward_max=0.0,  # a cost: every reward is <= 0
        observe=observe,
        sample_initial_state=sample_initial_state,
        action_low=[-1.0],
        action_high=[1.0],
        noise_std=[0.0, 0.0, 0.0, sigma * DT],
        horizon=200,
        dt=DT,
        gamma=0.99,
        termination=off_track,
        termination_reward=FAILURE_REWARD,
        observation_low=[-TRACK, -5.0, -1.0, -1.0, -10.0],
        observation_high=[TRACK, 5.0, 1.0, 1.0, 10.0],
        target_state=[0.0, 0.0, math.pi, 0.0],
        target_action=[0.0],
        angle_coordinates=[2],
        # every position, angle and velocity negated (theta = pi, upright, is -pi mod 2 pi),
        # the force negated
        reflection=Reflection(
            state_signs=[-1, -1, -1, -1], observation_signs=[-1, -1, 1, -1, -1], action_signs=[-1]
        ),
    )
