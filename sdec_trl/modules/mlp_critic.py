"""The plain MLP critic of the SAC baseline, with a batched ensemble evaluation."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = ["MLPCritic"]

_ACTIVATIONS = {"elu": nn.functional.elu, "relu": nn.functional.relu, "tanh": torch.tanh}


class MLPCritic(nn.Module):
    """``Q(o, a) = MLP([o, a])``: the critic of the SAC baseline (the paper's "SAC" row).

    It exposes the same two-stage interface as :class:`~sdec_trl.modules.SpectralCritic`
    (:meth:`embed`, then :meth:`head_values` for ``N`` stacked parameter sets), so that the
    baseline runs through exactly the same loss and training pipeline. The ensemble is
    evaluated with batched matrix products (``baddbmm``), one per layer for all heads.

    Args:
        obs_dim (int): width of the observation.
        action_dim (int): width of the action.
        hidden (sequence of int, optional): hidden widths. Defaults to ``(256, 256)``.
        activation (str, optional): ``"elu"``, ``"relu"`` or ``"tanh"``. Defaults to ``"elu"``.

    Examples:
        >>> import torch
        >>> from sdec_trl.modules import MLPCritic
        >>> critic = MLPCritic(3, 1)
        >>> critic(torch.zeros(4, 3), torch.zeros(4, 1)).shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        hidden: Sequence[int] = (256, 256),
        activation: str = "elu",
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}."
            )
        widths = [obs_dim + action_dim, *[int(h) for h in hidden], 1]
        if any(w < 1 for w in widths):
            raise ValueError(f"hidden widths must be positive, got {hidden!r}.")
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in itertools.pairwise(widths))
        self.activation = activation

    def embed(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, None]:
        """The network input ``[o, a]`` (there is no reward term in this critic)."""
        return torch.cat([observation, action.to(observation.dtype)], -1), None

    def head_values(self, x: torch.Tensor, reward: None, params: TensorDictBase) -> torch.Tensor:
        """``Q`` of the ``N`` parameter sets stacked in ``params`` on inputs ``x``: ``[N, *B]``."""
        act = _ACTIVATIONS[self.activation]
        flat = x.reshape(-1, x.shape[-1])
        h = None
        for i in range(len(self.layers)):
            weight = params.get(("layers", str(i), "weight"))  # [N, out, in]
            bias = params.get(("layers", str(i), "bias")).unsqueeze(1)  # [N, 1, out]
            h = flat.expand(weight.shape[0], *flat.shape) if h is None else act(h)
            h = torch.baddbmm(bias, h, weight.transpose(1, 2))
        return h[..., 0].reshape(h.shape[0], *x.shape[:-1])

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h, _ = self.embed(observation, action)
        act = _ACTIVATIONS[self.activation]
        for i, layer in enumerate(self.layers):
            h = layer(h if i == 0 else act(h))
        return h

    def ensemble_forward(
        self, observation: torch.Tensor, action: torch.Tensor, params: TensorDictBase
    ) -> torch.Tensor:
        """``Q`` of ``N`` stacked parameter sets: ``[N, *B, 1]``."""
        return self.values(observation, action, params).unsqueeze(-1)

    def values(
        self, observation: torch.Tensor, action: torch.Tensor, params: TensorDictBase
    ) -> torch.Tensor:
        """``Q`` of ``N`` stacked parameter sets at ``(o, a)``: ``[N, *B]``."""
        x, _ = self.embed(observation, action)
        return self.head_values(x, None, params)
