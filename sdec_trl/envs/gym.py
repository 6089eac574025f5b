"""A plain gymnasium adapter over the same torch dynamics, and the ``sdec_trl/...`` registrations.

Users of other libraries (stable-baselines3, CleanRL, ...) can run exactly the tasks of this
library: ``gymnasium.make("sdec_trl/Pendulum-v0", sigma=1.0)``. The adapter simulates one
copy in float64 and exposes float32 ``Box`` observation and action spaces.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from sdec_trl.errors import NonFiniteError
from sdec_trl.systems import ControlSystem, make_system

__all__ = ["GYM_IDS", "ControlSystemGymEnv", "register_gym_envs"]

#: gymnasium id -> built-in system name.
GYM_IDS = {
    "sdec_trl/Pendulum-v0": "pendulum",
    "sdec_trl/Pendubot-v0": "pendubot",
    "sdec_trl/CartPoleSwingUp-v0": "cartpole",
    "sdec_trl/Quadrotor2D-v0": "quadrotor2d",
}


class ControlSystemGymEnv(gym.Env):
    """A single-copy ``gymnasium.Env`` stepping ``s' = f(s, a) + eps`` of a ControlSystem.

    Observations are ``obs(s)`` as float32; ``info["state"]`` holds the physical state. An
    episode is truncated after the system's horizon and terminated on failure, exactly as in
    :class:`~sdec_trl.envs.ControlEnv`.

    Args:
        system (str or ControlSystem, optional): a built-in name or a user's system. Defaults
            to ``"pendulum"``.
        sigma (float, optional): noise level of a built-in system. Defaults to 0.
        render_mode (None): rendering is not supported.
        **system_options: options of the built-in system (e.g. ``terminate=True``).

    Examples:
        >>> import gymnasium as gym
        >>> import sdec_trl  # registers the environments
        >>> env = gym.make("sdec_trl/Pendulum-v0", sigma=1.0)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape
        (3,)
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self,
        system: str | ControlSystem = "pendulum",
        sigma: float | None = None,
        render_mode: str | None = None,
        **system_options,
    ) -> None:
        if render_mode is not None:
            raise ValueError(
                f"render_mode must be None (rendering is not supported), got {render_mode!r}."
            )
        if isinstance(system, ControlSystem):
            if sigma is not None or system_options:
                raise ValueError("sigma and system options apply to built-in system names only.")
            self.system = system
        else:
            self.system = make_system(system, 0.0 if sigma is None else sigma, **system_options)
        sys = self.system
        self.render_mode = None
        self.action_space = gym.spaces.Box(
            low=sys.action_low.numpy().astype(np.float32),
            high=sys.action_high.numpy().astype(np.float32),
            dtype=np.float32,
        )
        self.observation_space = gym.spaces.Box(
            low=-np.inf, high=np.inf, shape=(sys.obs_dim,), dtype=np.float32
        )
        self._noise_std = sys.noise_std.clone()
        self._state: torch.Tensor | None = None
        self._steps = 0
        self._rng: torch.Generator | None = None

    def _obs(self) -> np.ndarray:
        return self.system.observe(self._state[None])[0].numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._rng is None or seed is not None:
            self._rng = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**62)))
        if options and "state" in options:
            state = torch.as_tensor(options["state"], dtype=torch.float64).reshape(-1)
            if not bool(torch.isfinite(state).all()):
                raise ValueError(f"options['state'] must be finite, got {state.tolist()}.")
            if state.numel() != self.system.state_dim:
                raise ValueError(
                    f"options['state'] must have {self.system.state_dim} entries, got {state.numel()}."
                )
        else:
            state = self.system.sample_initial_state(1, self._rng, dtype=torch.float64)[0]
        self._state = state
        self._steps = 0
        return self._obs(), {"state": self._state.numpy().copy()}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step().")
        a = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(1, -1)
        if a.shape[-1] != self.system.action_dim:
            raise ValueError(
                f"action must have {self.system.action_dim} entries, got shape {np.shape(action)}."
            )
        s = self._state[None]
        reward = self.system.reward(s, a)
        nxt = self.system.dynamics(s, a)[0]
        if bool((self._noise_std > 0).any()):
            nxt = (
                nxt + torch.randn(nxt.shape, generator=self._rng, dtype=nxt.dtype) * self._noise_std
            )
        if not bool(torch.isfinite(nxt).all()):
            raise NonFiniteError(
                f"the next state of system {self.system.name!r} is not finite: {nxt.tolist()}.",
                function="dynamics",
            )
        reward, failed = self.system.failure_step(reward, nxt[None])
        reward, terminated = float(reward[0]), bool(failed[0])
        if not math.isfinite(reward):
            raise NonFiniteError(
                f"the reward of system {self.system.name!r} is not finite ({reward}) at state "
                f"{s[0].tolist()}, action {a[0].tolist()}.",
                function="reward",
            )
        self._state = nxt
        self._steps += 1
        truncated = (self._steps >= self.system.horizon) and not terminated
        return self._obs(), reward, terminated, truncated, {"state": nxt.numpy().copy()}


def register_gym_envs() -> None:
    """Registers the ``sdec_trl/...`` gymnasium ids (idempotent; done on ``import sdec_trl``)."""
    for env_id, name in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="sdec_trl.envs.gym:ControlSystemGymEnv",
                kwargs={"system": name},
                disable_env_checker=False,
            )
