"""Planar quadrotor hover (``quadrotor2d``).

See docs/systems.md. State ``[px, px_dot, pz, pz_dot, theta, theta_dot]``; two rotors with
thrust ``T_i = 0.075 clip(a_i, -1, 1) + 0.075`` in ``[0, 0.15]`` N; one RK4 step per control step.
The goal is to hover at ``px = 0, pz = 0.5``.
"""

from __future__ import annotations

import functools
import math

import torch

from sdec_trl.systems._math import rk4, wrap_angle
from sdec_trl.systems.base import ControlSystem
from sdec_trl.systems.reflection import Reflection

MASS = 0.027
GRAVITY = 10.0
IYY = 1.4e-5
ARM = 0.025
THRUST_SCALE = 0.075
DT = 0.008
HOVER_HEIGHT = 0.5
HOVER_ACTION = (MASS * GRAVITY / 2 - THRUST_SCALE) / THRUST_SCALE  # T1 = T2 = m g / 2
#: the hover: ``[px, px_dot, pz, pz_dot, theta, theta_dot]``
HOVER_STATE = (0.0, 0.0, HOVER_HEIGHT, 0.0, 0.0, 0.0)


def thrusts(action):
    return THRUST_SCALE * action + THRUST_SCALE


def _derivative(x, thrust):
    _, px_dot, _, pz_dot, theta, theta_dot = x.unbind(-1)
    t1, t2 = thrust.unbind(-1)
    total = t1 + t2
    px_ddot = total * torch.sin(theta) / MASS
    pz_ddot = total * torch.cos(theta) / MASS - GRAVITY
    theta_ddot = ARM * (t2 - t1) / (2.0 * IYY)
    return torch.stack([px_dot, px_ddot, pz_dot, pz_ddot, theta_dot, theta_ddot], -1)


def dynamics(state, action):
    return rk4(_derivative, state, thrusts(action), DT, 1)


def reward(state, action):
    return -(state[..., 0] ** 2 + (state[..., 2] - HOVER_HEIGHT) ** 2)


def observe(state):
    px, px_dot, pz, pz_dot, theta, theta_dot = state.unbind(-1)
    return torch.stack([px, px_dot, pz, pz_dot, torch.cos(theta), torch.sin(theta), theta_dot], -1)


def sample_initial_state(batch_size, generator):
    dev = generator.device
    base = torch.tensor(HOVER_STATE, device=dev)
    scale = torch.tensor([0.1, 0.01, 0.1, 0.01, 0.1, 0.01], device=dev)
    return base + torch.rand(batch_size, 6, generator=generator, device=dev) * scale


#: weights of the regularising cost about the hover, ``[px, px_dot, pz, pz_dot, theta,
#: theta_dot]`` and each rotor: the reward has none of these terms (no curvature in the action),
#: which LQR needs to be well-posed and a learned critic needs to rank the actions near the
#: hover (benchmarks/RESULTS.md, finding 17)
REGULARISING_STATE_COST = (0.0, 0.01, 0.0, 0.01, 0.01, 0.001)
REGULARISING_ACTION_COST = 1e-3
#: the ``"near"`` failure region: ``|px|``, ``|pz - 0.5|``, ``|theta|``, ``|theta_dot|`` limits
NEAR_LIMITS = (0.5, 0.5, math.radians(45.0), 10.0)
FAILURE_REGIONS = ("authors", "near")
#: a box of observations ``[px, px_dot, pz, pz_dot, cos theta, sin theta, theta_dot]`` about the
#: ``"near"`` region (its position, attitude and rate limits; speeds within 2 m/s, a choice, not
#: tuned): where the Nystrom landmarks of the drone's recipe lie. The observation box is 1,400
#: times as large in volume, so 512 landmarks drawn from it leave the hover almost uncovered
#: (benchmarks/RESULTS.md, finding 28)
NEAR_OBSERVATION_BOX = (
    (-0.5, -2.0, 0.0, -2.0, 0.7, -0.71, -10.0),
    (0.5, 2.0, 1.0, 2.0, 1.0, 0.71, 10.0),
)


def failed(state):
    return (
        (state[..., 0].abs() >= 2.0)
        | (state[..., 2].abs() >= 3.0)
        | (state[..., 4].abs() >= math.radians(85.0))
    )


def failed_near(state):
    px, dz, theta, rate = NEAR_LIMITS
    return (
        (state[..., 0].abs() >= px)
        | ((state[..., 2] - HOVER_HEIGHT).abs() >= dz)
        | (state[..., 4].abs() >= theta)
        | (state[..., 5].abs() >= rate)
    )


def regularising_cost(state, action):
    """``e^T Q e + R |a - a*|^2`` about the hover, with the weights above."""
    error = state - state.new_tensor(HOVER_STATE)
    error = torch.cat([error[..., :4], wrap_angle(error[..., 4:5]), error[..., 5:]], -1)
    cost = (error * error * state.new_tensor(REGULARISING_STATE_COST)).sum(-1)
    return cost + REGULARISING_ACTION_COST * ((action - HOVER_ACTION) ** 2).sum(-1)


def _costed_reward(state, action, c):
    return reward(state, action) - c * regularising_cost(state, action)


def make_quadrotor2d(
    sigma: float = 0.0,
    terminate: bool = False,
    failure_reward: float | None = None,
    training_cost: float = 0.0,
    failure_region: str = "authors",
) -> ControlSystem:
    """The planar quadrotor hover with noise ``sigma * dt`` on ``px``, ``pz`` and ``theta``.

    Args:
        sigma: noise level (``std = sigma * dt``).
        terminate: end episodes on failure (see ``failure_region``).
        failure_reward: with ``terminate``, the reward of a failed step (None: its own reward,
            so a failure ends the costs: the training problem's optimum is then to fail fast).
        training_cost: ``c >= 0``: the reward also pays ``c`` times :func:`regularising_cost`
            (velocities, attitude, rate and thrust about the hover, the weights the library's
            LQR adds). A training option: the drone's reward has no curvature in the action,
            so near the hover no fitted critic can rank the actions without it (finding 17);
            it biases the optimum: the LQR of the cost with ``c = 300`` scores -0.91 on the
            drone's own reward (sigma 0, the protocol's starts), the plain LQR -0.18.
        failure_region: with ``terminate``, ``"authors"`` (``|px| >= 2``, ``|pz| >= 3`` or
            ``|theta| >= 85`` degrees) or ``"near"`` (``|px| >= 0.5``, ``|pz - 0.5| >= 0.5``,
            ``|theta| >= 45`` degrees or ``|theta_dot| >= 10`` rad/s: what a hover controller
            never visits, so the critic fits values over a small region).
    """
    if failure_reward is not None and not terminate:
        raise ValueError(f"failure_reward={failure_reward!r} needs terminate=True.")
    if failure_region not in FAILURE_REGIONS:
        raise ValueError(
            f"failure_region must be one of {list(FAILURE_REGIONS)}, got {failure_region!r}."
        )
    if failure_region != "authors" and not terminate:
        raise ValueError(f"failure_region={failure_region!r} needs terminate=True.")
    if not (math.isfinite(float(training_cost)) and training_cost >= 0.0):
        raise ValueError(f"training_cost must be a finite float >= 0, got {training_cost!r}.")
    # a module-level function (picklable, like the rest of the system's functions)
    cost = functools.partial(_costed_reward, c=float(training_cost)) if training_cost else reward
    termination = None
    if terminate:
        termination = failed_near if failure_region == "near" else failed
    return ControlSystem(
        name="quadrotor2d",
        description="planar quadrotor hover at px = 0, pz = 0.5",
        state_dim=6,
        action_dim=2,
        dynamics=dynamics,
        reward=cost,
        reward_max=0.0,  # a cost: every reward is <= 0
        observe=observe,
        sample_initial_state=sample_initial_state,
        action_low=[-1.0, -1.0],
        action_high=[1.0, 1.0],
        noise_std=[sigma * DT, 0.0, sigma * DT, 0.0, sigma * DT, 0.0],
        horizon=180,
        dt=DT,
        gamma=0.99,
        termination=termination,
        termination_reward=failure_reward,
        observation_low=[-2.0, -5.0, -3.0, -5.0, -1.0, -1.0, -10.0],
        observation_high=[2.0, 5.0, 3.0, 5.0, 1.0, 1.0, 10.0],
        target_state=list(HOVER_STATE),
        target_action=[HOVER_ACTION, HOVER_ACTION],
        angle_coordinates=[4],
        # the mirror image about the vertical: px, px_dot, theta, theta_dot negated, the two
        # rotors swapped
        reflection=Reflection(
            state_signs=[-1, -1, 1, 1, -1, -1],
            observation_signs=[-1, -1, 1, 1, 1, -1, -1],
            action_signs=[1, 1],
            action_permutation=[1, 0],
        ),
    )
