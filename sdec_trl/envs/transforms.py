"""Environment transforms of the library (the spectral features live in sdec_trl.transforms)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from sdec_trl.checks import check_real
from sdec_trl.systems import ControlSystem

__all__ = ["DiscountedResets", "ExploringStarts"]


class DiscountedResets(Transform):
    """Ends each episode after every step with probability ``1 - gamma`` (as a truncation).

    With it, the states a collector visits follow the discounted occupancy measure
    ``d_pi(s) = (1 - gamma) sum_t gamma^t P(s_t = s)`` instead of the within-episode state
    distribution (Algorithm 1's optional sampling scheme). The ends are marked ``truncated``,
    not ``terminated``: the transition is real and value targets still bootstrap through it.

    Args:
        gamma (float): the discount, in ``(0, 1)``.
        seed (int, optional): seed of the transform's own generator.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from sdec_trl import make_env
        >>> from sdec_trl.envs import DiscountedResets
        >>> env = TransformedEnv(make_env("pendulum", num_envs=1000, seed=0), DiscountedResets(0.9, seed=0))
        >>> td = env.rollout(1)
        >>> 0.05 < td["next", "truncated"].float().mean().item() < 0.15  # about 1 - gamma
        True
    """

    def __init__(self, gamma: float, *, seed: int | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[])
        check_real("gamma", gamma, low=0.0, high=1.0, low_open=True, high_open=True)
        self.gamma = float(gamma)
        self.generator = torch.Generator()
        self.generator.manual_seed(
            int(torch.randint(2**62, ()).item()) if seed is None else int(seed)
        )

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        truncated = next_tensordict.get("truncated")
        draw = torch.rand(truncated.shape, generator=self.generator).to(truncated.device)
        stop = (draw >= self.gamma) & ~next_tensordict.get("terminated")
        next_tensordict.set("truncated", truncated | stop)
        next_tensordict.set("done", next_tensordict.get("done") | stop)
        return next_tensordict


class ExploringStarts(Transform):
    """Starts a share of the training episodes from states drawn uniformly from a box.

    The paper's analysis asks the sampling distribution to cover what the optimal policy
    visits (its Assumption "Regularity Condition for Stationary Distribution": the discounted
    state distribution ``d^pi`` of every policy has full support over the region on which an
    optimal policy is supported). A collector samples ``d^pi`` of the current policy, and on a
    swing-up that never catches the pole the states of a caught pole are never visited: the
    critic cannot learn that they are worth reaching. With a known simulator the episodes can
    start there: at each reset, every env being reset draws its state uniformly from
    ``[low, high]`` with probability ``probability``, and from the system's own initial
    distribution otherwise. Only the training env carries it; evaluations start from the
    system's own states.

    Args:
        system (ControlSystem): the system (its ``observe`` recomputes the observation).
        low (sequence of float): lower corner of the box, ``state_dim`` numbers in the
            system's state coordinates.
        high (sequence of float): upper corner, ``state_dim`` numbers, each ``>= low``.
        probability (float): the share of resets drawn from the box, in ``(0, 1]``.
        seed (int, optional): seed of the transform's own generator.

    Examples:
        >>> import math
        >>> from torchrl.envs import TransformedEnv
        >>> from sdec_trl import make_env
        >>> from sdec_trl.envs import ExploringStarts
        >>> base = make_env("cartpole", num_envs=1000, seed=0)
        >>> near_upright = ([-1.0, -1.0, math.pi - 0.5, -2.0], [1.0, 1.0, math.pi + 0.5, 2.0])
        >>> env = TransformedEnv(base, ExploringStarts(base.system, *near_upright, 0.5, seed=0))
        >>> theta = env.reset()["state"][:, 2]  # the system's own starts have theta in [0, pi]
        >>> 0.4 < (theta > math.pi).float().mean().item() * 2 < 0.6  # half the box is above pi
        True
    """

    def __init__(
        self,
        system: ControlSystem,
        low,
        high,
        probability: float,
        *,
        seed: int | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if not isinstance(system, ControlSystem):
            raise ValueError(
                f"system must be a sdec_trl.ControlSystem, got {type(system).__name__}."
            )
        self.system = system
        low_t, high_t = (
            _state_corner(name, corner, system) for name, corner in (("low", low), ("high", high))
        )
        if bool((high_t < low_t).any()):
            raise ValueError(
                f"high must be >= low in every coordinate, got low={low_t.tolist()} and "
                f"high={high_t.tolist()}."
            )
        self.register_buffer("low", low_t)
        self.register_buffer("high", high_t)
        self.probability = check_real("probability", probability, low=0.0, high=1.0, low_open=True)
        self.generator = torch.Generator()
        self.generator.manual_seed(
            int(torch.randint(2**62, ()).item()) if seed is None else int(seed)
        )

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # every env's state is redrawn here; TorchRL keeps only those of the envs being reset
        state = tensordict_reset.get("state")
        batch = state.shape[:-1]
        u = torch.rand(state.shape, generator=self.generator, dtype=torch.float64)
        pick = torch.rand(batch, generator=self.generator) < self.probability
        box = self.low + (self.high - self.low) * u
        box = box.to(device=state.device, dtype=state.dtype)
        state = torch.where(pick.to(state.device).unsqueeze(-1), box, state)
        tensordict_reset.set("state", state)
        tensordict_reset.set("observation", self.system.observe(state))
        return tensordict_reset

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(system={self.system.name!r}, low={self.low.tolist()}, "
            f"high={self.high.tolist()}, probability={self.probability})"
        )


def _state_corner(name: str, corner, system: ControlSystem) -> torch.Tensor:
    """A box corner as a float64 ``[state_dim]`` tensor of finite numbers, checked."""
    try:
        t = torch.as_tensor(corner, dtype=torch.float64).flatten()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {system.state_dim} numbers, got {corner!r}.") from exc
    if t.numel() != system.state_dim or not bool(torch.isfinite(t).all()):
        raise ValueError(
            f"{name} must be {system.state_dim} finite numbers (system {system.name!r}'s "
            f"state_dim), got {corner!r}."
        )
    return t
