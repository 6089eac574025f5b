"""Environment transforms of the library (the spectral features live in sdec_trl.transforms)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from sdec_trl.checks import check_real

__all__ = ["DiscountedResets"]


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
