"""The control-problem abstraction: ``s' = f(s, a) + eps``, ``eps ~ N(0, diag(noise_std^2))``.

This module knows nothing of TorchRL. A :class:`ControlSystem` bundles plain, batched,
differentiable torch functions (the noise-free dynamics ``f``, the reward ``r`` and the
observation map) with the numbers that define the stochastic control problem of the paper's
eq. ``nonlinear_control`` (noise level, action box, horizon, discount, time step, optional
failure termination). Every consumer (the batched environment, the spectral features, the
model-based baselines) calls the same functions, so the model and the simulator can never
disagree.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence

import torch
from torch._C._functorch import is_functorch_wrapped_tensor

from sdec_trl.checks import check_int, check_positive, check_real
from sdec_trl.systems._math import wrap_angle
from sdec_trl.systems.reflection import Reflection

__all__ = ["ControlSystem"]

Tensor = torch.Tensor

_PROBE_BATCH = 3


def _as_vector(value, name: str, length: int, *, allow_none: bool = False) -> Tensor | None:
    """Converts ``value`` to a float64 CPU vector of ``length`` entries, or raises a ValueError."""
    if value is None:
        if allow_none:
            return None
        raise ValueError(f"{name} is required: expected a sequence of {length} numbers.")
    try:
        vec = torch.as_tensor(value, dtype=torch.float64).detach().cpu().reshape(-1)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name} must be a sequence of {length} numbers, got {value!r}.") from err
    if vec.numel() != length:
        raise ValueError(
            f"{name} must have length {length} (one entry per coordinate), got length {vec.numel()}."
        )
    if not torch.isfinite(vec).all():
        raise ValueError(f"{name} must be finite, got {vec.tolist()}.")
    return vec


def _may_cache(tensor: Tensor) -> bool:
    """Whether a tensor made for a system's cache may be kept: not while torch.compile traces
    (a fake tensor; the traced graph makes its own) and not under a torch.func transform (the
    baselines' vmap of jacrev), whose wrapped tensors must not leak out of it (a later call, a
    deepcopy of the system: "Cannot access storage of TensorWrapper")."""
    if torch.compiler.is_compiling():
        return False
    return not is_functorch_wrapped_tensor(tensor)


class ControlSystem:
    """A stochastic nonlinear control problem ``s' = f(s, a) + eps`` (paper, eq. ``nonlinear_control``).

    The noise is Gaussian, ``eps ~ N(0, diag(noise_std^2))``, independent across steps; the
    per-coordinate ``noise_std`` may be zero for coordinates that are not perturbed. All
    functions are batched over leading dimensions and must be differentiable torch code (no
    numpy), so that the spectral features can back-propagate through ``f`` and ``r`` to the
    action and the baselines can linearise ``f`` with autograd.

    A user defines a system from plain functions, without subclassing::

        ControlSystem(name=..., state_dim=..., action_dim=..., dynamics=f, reward=r, ...)

    The system is validated once, when it is built, by a probe call on a small batch: a wrong
    output shape or dtype, or a non-finite output, raises a ``ValueError`` that names the
    offending function and the expected shape.

    The public methods :meth:`dynamics` and :meth:`reward` clip the action to the action box
    before calling the user's functions, so that the reward is always evaluated on the action
    actually applied (docs/systems.md, "Common conventions").

    Args:
        name (str): a short identifier (used in logs and run folders).
        state_dim (int): the width ``d`` of the physical state ``s``.
        action_dim (int): the width of the action ``a``.
        dynamics (callable): ``f(state, action) -> next_state``, noise-free, shapes
            ``[*B, state_dim], [*B, action_dim] -> [*B, state_dim]``.
        reward (callable): ``r(state, action) -> reward`` on the pre-step state, shape ``[*B]``.
        sample_initial_state (callable): ``(batch_size, generator) -> state`` of shape
            ``[batch_size, state_dim]``; must draw its randomness from ``generator`` (a
            ``torch.Generator``, whose ``device`` says where to create the tensors).
        action_low (sequence of float): lower bound of the action box, length ``action_dim``.
        action_high (sequence of float): upper bound of the action box, length ``action_dim``.
        noise_std (sequence of float): per-coordinate noise standard deviation of one step,
            length ``state_dim``, non-negative.
        horizon (int): episode length in steps (time-limit truncation).
        dt (float): the time step of one control step, in seconds.
        gamma (float, optional): discount in ``(0, 1)``. Defaults to 0.99.
        observe (callable, optional): observation map ``obs(state) -> observation`` of shape
            ``[*B, obs_dim]`` (angles as cos/sin). Defaults to the identity.
        termination (callable, optional): ``failed(next_state) -> bool`` of shape ``[*B]``; a
            failed step ends the episode (``terminated``).
        termination_reward (float, optional): the reward of a failed step, replacing
            ``r(s, a)`` for that step. ``None`` keeps ``r(s, a)``.
        reward_max (float, optional): an upper bound on every reward, ``r(s, a) <= reward_max``
            for all states and actions (and ``termination_reward <= reward_max``), e.g. 0 for
            a cost. Then no discounted return exceeds ``reward_max / (1 - gamma)`` (or
            ``reward_max`` itself, if negative, where episodes can end), a bound a learner may
            use (the SAC option ``value_cap``). ``None``: no bound is known.
        observation_low (sequence of float, optional): lower corner of a box holding the
            observations of interest (e.g. the default distribution of Nystrom landmarks).
        observation_high (sequence of float, optional): its upper corner.
        target_state (sequence of float, optional): the equilibrium state to regulate to.
        target_action (sequence of float, optional): the action that holds ``target_state``.
        angle_coordinates (sequence of int, optional): indices of the state coordinates that are
            angles (defined modulo ``2 pi``); :meth:`state_error` wraps their differences to
            ``[-pi, pi)``. ``None`` (the default) means no angle: the error is a plain difference.
        description (str, optional): a one-line human description.
        reflection (Reflection, optional): a reflection symmetry of the problem
            (``f(R s, G a) = R f(s, a)``, ``r(R s, G a) = r(s, a)``; see
            :class:`~sdec_trl.systems.Reflection`), checked numerically when the system is
            built. A learner may build it in (the SAC option ``symmetry``). ``None``: none
            is known.

    Examples:
        >>> import torch
        >>> from sdec_trl import ControlSystem
        >>> def f(s, a):  # a damped point mass, state [position, velocity]
        ...     pos, vel = s.unbind(-1)
        ...     vel = vel + 0.1 * (a[..., 0] - 0.5 * vel)
        ...     return torch.stack([pos + 0.1 * vel, vel], -1)
        >>> def r(s, a):
        ...     return -(s[..., 0] ** 2) - 0.01 * a[..., 0] ** 2
        >>> def s0(batch_size, generator):
        ...     return torch.rand(batch_size, 2, generator=generator, device=generator.device) - 0.5
        >>> system = ControlSystem(
        ...     name="mass", state_dim=2, action_dim=1, dynamics=f, reward=r,
        ...     sample_initial_state=s0, action_low=[-1.0], action_high=[1.0],
        ...     noise_std=[0.0, 0.01], horizon=100, dt=0.1)
        >>> system.dynamics(torch.zeros(4, 2), torch.ones(4, 1)).shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        *,
        name: str,
        state_dim: int,
        action_dim: int,
        dynamics: Callable[[Tensor, Tensor], Tensor],
        reward: Callable[[Tensor, Tensor], Tensor],
        sample_initial_state: Callable[[int, torch.Generator], Tensor],
        action_low: Sequence[float],
        action_high: Sequence[float],
        noise_std: Sequence[float],
        horizon: int,
        dt: float,
        gamma: float = 0.99,
        observe: Callable[[Tensor], Tensor] | None = None,
        termination: Callable[[Tensor], Tensor] | None = None,
        termination_reward: float | None = None,
        reward_max: float | None = None,
        observation_low: Sequence[float] | None = None,
        observation_high: Sequence[float] | None = None,
        target_state: Sequence[float] | None = None,
        target_action: Sequence[float] | None = None,
        angle_coordinates: Sequence[int] | None = None,
        description: str = "",
        reflection: Reflection | None = None,
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ValueError(f"name must be a non-empty string, got {name!r}.")
        check_int("state_dim", state_dim)
        check_int("action_dim", action_dim)
        for arg, fn in (
            ("dynamics", dynamics),
            ("reward", reward),
            ("sample_initial_state", sample_initial_state),
        ):
            if not callable(fn):
                raise ValueError(f"{arg} must be callable, got {type(fn).__name__}.")
        for arg, fn in (("observe", observe), ("termination", termination)):
            if fn is not None and not callable(fn):
                raise ValueError(f"{arg} must be callable or None, got {type(fn).__name__}.")
        check_int("horizon", horizon)
        check_positive("dt", dt)
        check_real("gamma", gamma, low=0.0, high=1.0, low_open=True, high_open=True)
        if termination_reward is not None:
            if not math.isfinite(float(termination_reward)):
                raise ValueError(f"termination_reward must be finite, got {termination_reward!r}.")
            if termination is None:
                raise ValueError("termination_reward was given without a termination function.")
        if reward_max is not None:
            check_real("reward_max", reward_max)
            if termination_reward is not None and float(termination_reward) > float(reward_max):
                raise ValueError(
                    f"termination_reward ({termination_reward}) exceeds reward_max ({reward_max}): "
                    "reward_max must bound every reward."
                )

        self.name = name
        self.description = description
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.horizon = horizon
        self.dt = float(dt)
        self.gamma = float(gamma)
        self.termination_reward = None if termination_reward is None else float(termination_reward)
        self.reward_max = None if reward_max is None else float(reward_max)
        self._dynamics = dynamics
        self._reward = reward
        self._observe = observe
        self._termination = termination
        self._sample_initial_state = sample_initial_state

        self.action_low = _as_vector(action_low, "action_low", action_dim)
        self.action_high = _as_vector(action_high, "action_high", action_dim)
        if not (self.action_low < self.action_high).all():
            raise ValueError(
                f"action_low must be below action_high in every coordinate, got "
                f"{self.action_low.tolist()} and {self.action_high.tolist()}."
            )
        self.noise_std = _as_vector(noise_std, "noise_std", state_dim)
        if (self.noise_std < 0).any():
            raise ValueError(f"noise_std must be non-negative, got {self.noise_std.tolist()}.")
        self.target_state = _as_vector(target_state, "target_state", state_dim, allow_none=True)
        self.target_action = _as_vector(target_action, "target_action", action_dim, allow_none=True)
        if (self.target_state is None) != (self.target_action is None):
            raise ValueError("target_state and target_action must be given together.")
        self.angle_coordinates = self._check_angle_coordinates(angle_coordinates)
        self._bounds_cache: dict = {}

        self.obs_dim = self._validate()
        self.observation_low = _as_vector(
            observation_low, "observation_low", self.obs_dim, allow_none=True
        )
        self.observation_high = _as_vector(
            observation_high, "observation_high", self.obs_dim, allow_none=True
        )
        if (self.observation_low is None) != (self.observation_high is None):
            raise ValueError("observation_low and observation_high must be given together.")
        if (
            self.observation_low is not None
            and not (self.observation_low < self.observation_high).all()
        ):
            raise ValueError("observation_low must be below observation_high in every coordinate.")
        if reflection is not None:
            if not isinstance(reflection, Reflection):
                raise ValueError(
                    f"reflection must be a sdec_trl.systems.Reflection or None, got "
                    f"{type(reflection).__name__}."
                )
            reflection.check(self)
        self.reflection = reflection

    # ------------------------------------------------------------------ validation
    def _validate(self) -> int:
        """One probe call of every function; returns the observation width."""
        gen = torch.Generator().manual_seed(0)
        b = _PROBE_BATCH
        state = self._sample_initial_state(b, gen)
        self._check_tensor(
            state,
            "sample_initial_state(batch_size, generator)",
            (b, self.state_dim),
            "(batch_size, state_dim)",
        )
        state = state.to(torch.float32)
        frac = torch.linspace(0.25, 0.75, b, dtype=torch.float64)[:, None]
        action = (self.action_low + frac * (self.action_high - self.action_low)).float()
        probe = state.clone(), action.clone()
        nxt = self.dynamics(state, action)
        self._check_unchanged("dynamics(state, action)", (state, action), probe)
        self._check_tensor(
            nxt, "dynamics(state, action)", (b, self.state_dim), "(batch, state_dim)"
        )
        rew = self.reward(state, action)
        self._check_unchanged("reward(state, action)", (state, action), probe)
        self._check_tensor(rew, "reward(state, action)", (b,), "(batch,)")
        if self.reward_max is not None and (rew > self.reward_max).any():
            raise ValueError(
                f"reward(state, action) returned {rew.max().item():g} on the probe batch, above "
                f"reward_max = {self.reward_max:g}: reward_max must bound every reward."
            )
        obs = self.observe(state)
        self._check_unchanged("observe(state)", (state,), probe[:1])
        if not isinstance(obs, Tensor) or obs.dim() != 2 or obs.shape[0] != b:
            shape = tuple(obs.shape) if isinstance(obs, Tensor) else type(obs).__name__
            raise ValueError(
                f"observe(state) returned {shape} for a state batch of shape {(b, self.state_dim)}; "
                f"expected shape ({b}, obs_dim) = (batch, obs_dim)."
            )
        self._check_tensor(obs, "observe(state)", (b, obs.shape[1]), "(batch, obs_dim)")
        if self._termination is not None:
            failed = self._termination(nxt)
            if (
                not isinstance(failed, Tensor)
                or failed.dtype != torch.bool
                or tuple(failed.shape) != (b,)
            ):
                what = (
                    f"shape {tuple(failed.shape)} and dtype {failed.dtype}"
                    if isinstance(failed, Tensor)
                    else type(failed).__name__
                )
                raise ValueError(
                    f"termination(next_state) returned {what}; expected a torch.bool tensor of "
                    f"shape ({b},) = (batch,)."
                )
        return int(obs.shape[1])

    def _check_angle_coordinates(self, value) -> tuple[int, ...] | None:
        if value is None:
            return None
        expected = f"a sequence of unique integers in [0, {self.state_dim}) (state coordinates)"
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ValueError(f"angle_coordinates must be {expected}, got {value!r}.")
        try:
            if any(isinstance(i, bool) for i in value):
                raise TypeError
            indices = tuple(operator.index(i) for i in value)
        except TypeError as err:
            raise ValueError(f"angle_coordinates must be {expected}, got {value!r}.") from err
        if not all(0 <= i < self.state_dim for i in indices):
            raise ValueError(f"angle_coordinates must be {expected}, got {value!r}.")
        if len(set(indices)) != len(indices):
            raise ValueError(
                f"angle_coordinates must be {expected}; got the repeated indices {value!r}."
            )
        return indices

    @staticmethod
    def _check_unchanged(what: str, inputs: tuple, copies: tuple) -> None:
        """A function of the system must not write into its inputs (the env keeps them)."""
        for name, x, y in zip(("state", "action"), inputs, copies):
            if not torch.equal(x, y):
                raise ValueError(
                    f"{what} modified its input {name} in place; compute on a copy "
                    f"(e.g. {name} = {name}.clone()) or return new tensors."
                )

    @staticmethod
    def _check_tensor(value, what: str, shape: tuple, shape_doc: str) -> None:
        if not isinstance(value, Tensor):
            raise ValueError(
                f"{what} must return a torch.Tensor of shape {shape_doc}, got {type(value).__name__}."
            )
        if tuple(value.shape) != shape:
            raise ValueError(
                f"{what} returned shape {tuple(value.shape)}; expected {shape} = {shape_doc}."
            )
        if value.dtype != torch.float32:
            raise ValueError(
                f"{what} returned dtype {value.dtype} for float32 inputs; expected torch.float32 "
                "(the output must keep the input's floating dtype)."
            )
        if not torch.isfinite(value).all():
            raise ValueError(f"{what} returned non-finite values on the probe batch: {value}.")

    # ------------------------------------------------------------------ maths
    def _bounds(self, like: Tensor) -> tuple[Tensor, Tensor]:
        key = (like.device, like.dtype)
        cached = self._bounds_cache.get(key)
        if cached is None:
            cached = (self.action_low.to(like), self.action_high.to(like))
            if _may_cache(cached[0]):
                self._bounds_cache[key] = cached
        return cached

    def clip_action(self, action: Tensor) -> Tensor:
        """Clips ``action`` to the action box (differentiable inside the box)."""
        low, high = self._bounds(action)
        return torch.clamp(action, low, high)

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        """Noise-free next state ``f(s, clip(a))``, shape ``[*B, state_dim]``."""
        return self._dynamics(state, self.clip_action(action))

    def reward(self, state: Tensor, action: Tensor) -> Tensor:
        """Reward ``r(s, clip(a))`` on the pre-step state, shape ``[*B]``."""
        return self._reward(state, self.clip_action(action))

    def state_error(self, state: Tensor, reference: Tensor) -> Tensor:
        """The difference ``state - reference``, with the angle coordinates wrapped to ``[-pi, pi)``.

        This is the error a linear feedback about an equilibrium (or about a nominal trajectory)
        must see: an angle that grew by ``2 pi`` (the pendulum's unwrapped ``theta``) or that
        crossed the wrapping point (the pendubot's) is the same configuration. Broadcasts over
        leading dimensions and is differentiable (the wrap has slope 1 almost everywhere).

        Args:
            state (Tensor): states of shape ``[*B, state_dim]``.
            reference (Tensor): reference states, broadcastable to ``state``.

        Examples:
            >>> import math, torch
            >>> from sdec_trl import make_system
            >>> pendulum = make_system("pendulum")  # angle_coordinates = (0,): theta
            >>> x = torch.tensor([[2 * math.pi + 0.1, 0.5]], dtype=torch.float64)
            >>> pendulum.state_error(x, pendulum.target_state).round(decimals=6).tolist()
            [[0.1, 0.5]]
        """
        error = state - reference.to(state)
        if not self.angle_coordinates:
            return error
        mask = self._angle_mask(error)
        return torch.where(mask, wrap_angle(error), error)

    def _angle_mask(self, like: Tensor) -> Tensor:
        key = ("angles", like.device)
        mask = self._bounds_cache.get(key)
        if mask is None:
            mask = torch.zeros(self.state_dim, dtype=torch.bool, device=like.device)
            mask[list(self.angle_coordinates)] = True
            if _may_cache(mask):
                self._bounds_cache[key] = mask
        return mask

    def observe(self, state: Tensor) -> Tensor:
        """Observation ``obs(s)`` (angles as cos/sin), shape ``[*B, obs_dim]``."""
        if self._observe is None:
            return state
        return self._observe(state)

    def require_target(self, user: str) -> None:
        """Raises ``ValueError`` naming ``user`` (what needs it) when the system has no target
        equilibrium (``target_state`` / ``target_action`` are None)."""
        if self.target_state is None:
            raise ValueError(
                f"{user} needs a target equilibrium, but system {self.name!r} has none "
                "(target_state / target_action are None): build the ControlSystem with "
                "target_state= and target_action=."
            )

    def require_reflection(self, user: str) -> None:
        """Raises ``ValueError`` naming ``user`` (what needs it) when the system has no
        reflection symmetry (``reflection`` is None)."""
        if self.reflection is None:
            raise ValueError(
                f"{user} needs a system with a reflection; {self.name!r} has none (build the "
                "ControlSystem with reflection=sdec_trl.Reflection(...))."
            )

    @property
    def is_noisy(self) -> bool:
        """Whether any coordinate of the step noise has a positive standard deviation."""
        return bool((self.noise_std > 0).any())

    @property
    def has_termination(self) -> bool:
        """Whether the system ends episodes on failure."""
        return self._termination is not None

    def is_failure(self, state: Tensor) -> Tensor:
        """Boolean failure mask of shape ``[*B]`` (all False without a termination function)."""
        if self._termination is None:
            return torch.zeros(state.shape[:-1], dtype=torch.bool, device=state.device)
        return self._termination(state)

    def failure_step(self, reward: Tensor, next_state: Tensor) -> tuple[Tensor, Tensor]:
        """A step's failure semantics, as every rollout of the library counts it.

        Returns ``(reward, failed)``: ``failed = is_failure(next_state)``, and the step's
        ``reward`` replaced by ``termination_reward`` where it failed (when the system has one).
        The env, the gymnasium adapter and the model-based planners all use this one rule.
        """
        failed = self.is_failure(next_state)
        if self.termination_reward is not None:
            reward = torch.where(failed, reward.new_tensor(self.termination_reward), reward)
        return reward, failed

    def sample_initial_state(
        self,
        batch_size: int,
        generator: torch.Generator | None = None,
        *,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """Draws ``batch_size`` initial states from ``generator`` (on the generator's device)."""
        if generator is None:
            generator = torch.Generator().manual_seed(int(torch.randint(2**62, ()).item()))
        state = self._sample_initial_state(int(batch_size), generator)
        return state.to(device=generator.device, dtype=dtype)

    def __repr__(self) -> str:
        noise = [round(v, 6) for v in self.noise_std.tolist()]
        return (
            f"ControlSystem(name={self.name!r}, state_dim={self.state_dim}, "
            f"action_dim={self.action_dim}, obs_dim={self.obs_dim}, horizon={self.horizon}, "
            f"dt={self.dt}, gamma={self.gamma}, noise_std={noise})"
        )
