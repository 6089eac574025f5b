"""The batched TorchRL environment over any :class:`~sdec_trl.ControlSystem`.

One :class:`ControlEnv` simulates ``num_envs`` independent copies of the system as batched
tensors: a step is one call of the system's dynamics on a ``[num_envs, state_dim]`` tensor, so
thousands of copies cost little more than one. The env is stateless in TorchRL's sense (like
``torchrl.envs.custom.PendulumEnv``): the physical ``state`` and the ``episode_step`` travel in
the TensorDict, which lets planners and tests reset it to any state with ``set_state=True``.
"""

from __future__ import annotations

import operator

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from sdec_trl.checks import check_int
from sdec_trl.errors import NonFiniteError
from sdec_trl.systems import ControlSystem, make_system

__all__ = ["ControlEnv", "check_seed", "make_env"]


def check_seed(seed) -> int:
    """A seed is an integer in ``[0, 2**64)`` (what ``torch.Generator.manual_seed`` takes)."""
    try:
        value = operator.index(seed) if not isinstance(seed, bool) else None
    except TypeError:
        value = None
    if value is None or not 0 <= value < 2**64:
        raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}.")
    return value


class ControlEnv(EnvBase):
    """A batch of ``num_envs`` copies of a control system, stepping ``s' = f(s, a) + eps``.

    Keys (all with leading batch dimension ``num_envs``):

    - ``"state"``: the physical state ``s`` (``[state_dim]``), also an input of ``step``;
    - ``"observation"``: ``obs(s)`` (``[obs_dim]``, angles as cos/sin);
    - ``"episode_step"``: steps since the last reset (``[1]``, int64);
    - ``"action"``: bounded by the system's action box (``[action_dim]``); actions outside the
      box are clipped before they reach ``f`` and ``r``;
    - ``"reward"``: ``r(s, a)`` on the pre-step state (``[1]``), replaced by the system's
      ``termination_reward`` on a failed step;
    - ``"done"``, ``"terminated"``, ``"truncated"`` (``[1]``, bool): ``terminated`` on failure,
      ``truncated`` when ``episode_step`` reaches the system's horizon.

    The noise ``eps ~ N(0, diag(noise_std^2))`` and the initial states are drawn from the env's
    own ``torch.Generator`` (on the env's device): the same seed gives the same rollout.

    Args:
        system (ControlSystem): the control problem to simulate.
        num_envs (int, optional): number of parallel copies. Defaults to 1.
        device (torch.device or str, optional): where the tensors live. Defaults to CPU.
        seed (int, optional): seed of the env's generator; a random one if ``None``.
        dtype (torch.dtype, optional): floating dtype of states, observations, actions and
            rewards. Defaults to ``torch.float32``.
        check_finite (bool, optional): raise :class:`~sdec_trl.errors.NonFiniteError` as soon
            as a step produces a non-finite next state or reward, naming the function at fault
            (one device synchronisation per step for both). Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_env
        >>> env = make_env("pendulum", num_envs=8, sigma=1.0, seed=0)
        >>> rollout = env.rollout(200)
        >>> rollout.shape
        torch.Size([8, 200])
        >>> bool(rollout["next", "truncated"][:, -1].all())
        True
    """

    batch_locked = True
    _supports_set_state = True

    def __init__(
        self,
        system: ControlSystem,
        num_envs: int = 1,
        *,
        device: torch.device | str | None = None,
        seed: int | None = None,
        dtype: torch.dtype = torch.float32,
        check_finite: bool = True,
    ) -> None:
        if not isinstance(system, ControlSystem):
            raise ValueError(
                f"system must be a sdec_trl.ControlSystem, got {type(system).__name__}."
            )
        check_int("num_envs", num_envs)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}.")
        device = torch.device("cpu") if device is None else torch.device(device)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.system = system
        self.num_envs = num_envs
        self.dtype = dtype
        self.check_finite = check_finite
        self._noise_std = system.noise_std.to(device=device, dtype=dtype)
        self._noisy = system.is_noisy
        self._make_specs()
        if seed is None:
            seed = int(torch.randint(2**62, ()).item())
        self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, sys, dev, dt = self.num_envs, self.system, self.device, self.dtype
        self.observation_spec = Composite(
            state=Unbounded(shape=(n, sys.state_dim), dtype=dt, device=dev),
            observation=Unbounded(shape=(n, sys.obs_dim), dtype=dt, device=dev),
            episode_step=Bounded(
                low=0, high=sys.horizon, shape=(n, 1), dtype=torch.int64, device=dev
            ),
            shape=(n,),
            device=dev,
        )
        # Stateless: the env reads the state and the step count back from the input.
        self.state_spec = Composite(
            state=self.observation_spec["state"].clone(),
            episode_step=self.observation_spec["episode_step"].clone(),
            shape=(n,),
            device=dev,
        )
        self.action_spec = Bounded(
            low=sys.action_low.to(dt).expand(n, sys.action_dim),
            high=sys.action_high.to(dt).expand(n, sys.action_dim),
            shape=(n, sys.action_dim),
            dtype=dt,
            device=dev,
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=dt, device=dev)
        done = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=done.clone(),
            terminated=done.clone(),
            truncated=done.clone(),
            shape=(n,),
            device=dev,
        )

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(2**62, ()).item())
        seed = check_seed(seed)
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(seed))

    # ------------------------------------------------------------------ dynamics
    def _check_state(self, state: torch.Tensor, what: str, action: torch.Tensor | None = None):
        if not self.check_finite:
            return
        finite = torch.isfinite(state).all(-1)
        if not bool(finite.all()):
            raise self._non_finite(what, "reset state", ~finite, action)

    def _non_finite(self, what, function, bad, action=None) -> NonFiniteError:
        indices = bad.nonzero().flatten()[:8].tolist()
        hint = ""
        if action is not None and not bool(torch.isfinite(action).all()):
            hint = " The action itself was not finite."
        return NonFiniteError(
            f"{what} of system {self.system.name!r} is not finite at env indices {indices} "
            f"(first 8 shown).{hint}",
            function=function,
        )

    def _check_step(self, next_state, reward, action) -> None:
        """Next state and reward finite (one device synchronisation for both)."""
        finite_state = torch.isfinite(next_state).all(-1)
        finite_reward = torch.isfinite(reward)
        if bool((finite_state & finite_reward).all()):
            return
        if not bool(finite_state.all()):
            raise self._non_finite(
                "the next state s' = f(s, a) + eps (the dynamics)",
                "dynamics",
                ~finite_state,
                action,
            )
        raise self._non_finite("the reward r(s, a)", "reward", ~finite_reward, action)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        system = self.system
        state = tensordict.get("state")
        action = tensordict.get("action")
        if action.shape[-1:] != (system.action_dim,):
            raise ValueError(
                f"the action of system {system.name!r} has shape {tuple(action.shape)}; expected "
                f"(..., {system.action_dim}) = (..., action_dim)."
            )
        reward = system.reward(state, action)
        next_state = system.dynamics(state, action)
        if self._noisy:
            noise = torch.randn(
                next_state.shape, generator=self.rng, device=self.device, dtype=self.dtype
            )
            next_state = next_state + noise * self._noise_std
        reward, terminated = system.failure_step(reward, next_state)
        if self.check_finite:
            self._check_step(next_state, reward, action)
        step_count = tensordict.get("episode_step") + 1
        terminated = terminated.unsqueeze(-1)
        truncated = (step_count >= system.horizon) & ~terminated
        return TensorDict(
            {
                "state": next_state,
                "observation": system.observe(next_state),
                "episode_step": step_count,
                "reward": reward.unsqueeze(-1),
                "done": terminated | truncated,
                "terminated": terminated,
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        given = (
            tensordict.get("state", None)
            if tensordict is not None and kwargs.get("set_state")
            else None
        )
        if given is not None:
            state = given.to(device=self.device, dtype=self.dtype)
            if tuple(state.shape) != (self.num_envs, self.system.state_dim):
                raise ValueError(
                    f"reset(set_state=True) got a 'state' of shape {tuple(state.shape)}; expected "
                    f"({self.num_envs}, {self.system.state_dim}) = (num_envs, state_dim)."
                )
            self._check_state(state, "the reset state")
        else:
            state = self.system.sample_initial_state(self.num_envs, self.rng, dtype=self.dtype)
        zeros = torch.zeros((self.num_envs, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "state": state,
                "observation": self.system.observe(state),
                "episode_step": torch.zeros(
                    (self.num_envs, 1), dtype=torch.int64, device=self.device
                ),
                "done": zeros,
                "terminated": zeros.clone(),
                "truncated": zeros.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def __repr__(self) -> str:
        return (
            f"ControlEnv(system={self.system.name!r}, num_envs={self.num_envs}, "
            f"device={self.device}, dtype={self.dtype})"
        )


def make_env(
    name_or_system: str | ControlSystem,
    num_envs: int = 1,
    *,
    sigma: float | None = None,
    device: torch.device | str | None = None,
    seed: int | None = None,
    dtype: torch.dtype = torch.float32,
    check_finite: bool = True,
    **system_options,
) -> ControlEnv:
    """Builds a batched :class:`ControlEnv` over a built-in system name or a ControlSystem.

    Args:
        name_or_system (str or ControlSystem): a name from :data:`sdec_trl.systems.SYSTEMS`
            (``pendulum``, ``pendubot``, ``cartpole``, ``quadrotor2d``) or a user's system.
        num_envs (int, optional): number of parallel copies. Defaults to 1.
        sigma (float, optional): noise level of a built-in system (``std = sigma * dt``).
            Defaults to 0. Not accepted with a ControlSystem, which carries its own noise.
        device, seed, dtype, check_finite: see :class:`ControlEnv`.
        **system_options: options of the built-in system (e.g. ``terminate=True``).

    Examples:
        >>> from sdec_trl import make_env
        >>> env = make_env("cartpole", num_envs=4, sigma=1.0, seed=1)
        >>> env.reset()["observation"].shape
        torch.Size([4, 5])
    """
    if isinstance(name_or_system, ControlSystem):
        if sigma is not None or system_options:
            raise ValueError(
                "sigma and system options apply to built-in system names only; a ControlSystem "
                "carries its own noise_std."
            )
        system = name_or_system
    else:
        system = make_system(name_or_system, 0.0 if sigma is None else sigma, **system_options)
    return ControlEnv(
        system, num_envs, device=device, seed=seed, dtype=dtype, check_finite=check_finite
    )
