"""The spectral critic: a Q-function linear in the spectral dynamics embedding.

For a policy pi, the paper's eq. ``q_linear`` gives ``Q^pi(s, a) = r(s, a) + gamma E[V^pi(s')]``
and the spectral factorisation makes the second term linear in features of ``f(s, a)``. The
practical SDEC of the paper's "Simulations" section parameterises

    Q(s, a) = r(s, a) + gamma * (w^T psi_bar(s, a) + b),

with ``psi_bar`` the random Fourier or Nystrom features of ``obs(f(s, a))`` (optionally
normalised as in the authors' code), ``w`` and ``b`` the trained linear head. An optional
known part of the value (:mod:`sdec_trl.modules.value_prior`) is added beside the reward.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from sdec_trl.checks import check_int, check_positive, check_real
from sdec_trl.modules.fourier_heads import normalized_fourier_heads
from sdec_trl.transforms import RandomFourierFeatures, SpectralFeatures

__all__ = ["SpectralCritic"]


class SpectralCritic(nn.Module):
    """``Q(s, a) = c r(s, a) + gamma * (w^T psi_bar(s, a) + b)`` on a spectral feature transform.

    The features are fixed (buffers of the transform); only the head ``(w, b)`` and, with
    ``normalize=True``, the normalisation gain are trained. Gradients flow through ``f`` and
    ``r`` to the action, which the SAC actor update needs.

    Normalisation (optional, the authors' choice): ``psi_bar = scale * g * LayerNorm(psi)``
    with a learnable gain ``g`` (initialised to one), zero bias, and a fixed ``scale`` (they
    used 10 for random features, 50 for Nystrom). Without it, ``psi_bar = scale * psi``.

    :meth:`ensemble_forward` evaluates several heads (the clipped double-Q ensemble of
    :class:`~sdec_trl.losses.SpectralSACLoss`) from one feature evaluation: the heads share
    the features, so ``N`` heads cost one feature map plus an ``[m, N]`` product.

    Args:
        features (SpectralFeatures): a :class:`~sdec_trl.transforms.RandomFourierFeatures` or
            :class:`~sdec_trl.transforms.NystromFeatures` (its ``append_reward`` is ignored: the
            reward enters ``Q`` with coefficient one, as in the paper).
        normalize (bool, optional): apply the LayerNorm normalisation. Defaults to False.
        scale (float, optional): fixed multiplier of the features. Defaults to 1.0.
        discount (float, optional): the ``gamma`` in front of the head; defaults to the
            system's discount.
        reward_scale (float, optional): the ``c`` of ``Q = c r + gamma (...)``: must equal the
            training-time reward scaling of the environment (1 when rewards are not scaled).
        heads (int, optional): independent feature blocks, one per head of the ensemble: the
            ``m`` features split into ``heads`` blocks of ``m / heads`` (each block normalised
            on its own), head ``j`` reading block ``j`` only. With random features the blocks
            are independent draws, so the heads are independent estimates and the clipped
            double-Q minimum is a real lower estimate; with shared features (``heads = 1``,
            the default) every head is a least-squares fit of the same targets on the same
            features and at convergence they coincide. :meth:`forward` uses block 0.
        fuse (bool, optional): let :meth:`values` (what the SAC loss calls) evaluate
            layer-normalised random features without writing the ``[B, m]`` feature matrix
            (see :attr:`fused`). Defaults to True.
        value_prior (nn.Module, optional): a known part ``V_0`` of the continuation value, a
            map from next states ``f(s, a)`` ``[*B, n]`` to ``[*B]`` (e.g.
            :func:`~sdec_trl.baselines.lqr.lqr_value_prior`, the discounted LQR cost-to-go
            about the goal): ``Q = c r + gamma (c V_0(f(s, a)) + w^T psi_bar + b)``, so the
            head fits the residual (:mod:`sdec_trl.modules.value_prior`). Defaults to None.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.modules import SpectralCritic
        >>> from sdec_trl.transforms import RandomFourierFeatures
        >>> system = make_system("pendulum")
        >>> critic = SpectralCritic(RandomFourierFeatures(system, 128, seed=0))
        >>> s, a = torch.zeros(5, 2), torch.zeros(5, 1, requires_grad=True)
        >>> q = critic(s, a)
        >>> q.shape
        torch.Size([5, 1])
        >>> q.sum().backward(); a.grad.shape  # gradients reach the action through f and r
        torch.Size([5, 1])
    """

    def __init__(
        self,
        features: SpectralFeatures,
        *,
        normalize: bool = False,
        scale: float = 1.0,
        discount: float | None = None,
        reward_scale: float = 1.0,
        heads: int = 1,
        fuse: bool = True,
        value_prior: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if value_prior is not None and not isinstance(value_prior, nn.Module):
            raise ValueError(
                f"value_prior must be an nn.Module (next state -> value), got "
                f"{type(value_prior).__name__}."
            )
        self.value_prior = value_prior
        if not isinstance(features, SpectralFeatures):
            raise ValueError(
                f"features must be a SpectralFeatures transform, got {type(features).__name__}."
            )
        self.features = features
        self.normalize = bool(normalize)
        self.scale = check_positive("scale", scale)
        self.reward_scale = check_positive("reward_scale", reward_scale)
        self.discount = check_real(
            "discount",
            features.system.gamma if discount is None else discount,
            low=0.0,
            high=1.0,
            low_open=True,
        )
        check_int("heads", heads)
        if features.num_features % heads:
            raise ValueError(
                f"the {features.num_features} features do not split into {heads} equal blocks."
            )
        self.heads = heads
        m = features.num_features // heads
        dtype = features._feature_dtype()
        self.head = nn.Linear(m, 1, dtype=dtype)
        if self.normalize:
            self.gain = nn.Parameter(torch.ones(m, dtype=dtype))
        self.fuse = bool(fuse)

    @property
    def fused(self) -> bool:
        """Whether :meth:`values` evaluates the heads by
        :func:`~sdec_trl.modules.fourier_heads.normalized_fourier_heads` (``fuse`` and
        layer-normalised random features in one block with ``alpha = 0``)."""
        return (
            self.fuse
            and self.normalize
            and self.heads == 1
            and isinstance(self.features, RandomFourierFeatures)
            and self.features.alpha == 0.0
        )

    @property
    def num_features(self) -> int:
        return self.features.num_features

    def embed(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(psi_bar / (scale g), c r)``: the features before the fixed scale and the learnable
        gain (both are applied to the head's weights, an ``m``-vector, rather than to the
        ``[B, m]`` features), and the known part of ``Q``: the scaled reward, plus ``gamma c
        V_0(f(s, a))`` with a ``value_prior``.

        This part has no trainable parameter; :meth:`head_values` applies the heads.
        """
        next_state, z = self.features.next_state_and_point(state, action)
        psi = self.features.feature_map(z)
        if self.normalize and self.heads > 1:
            blocks = psi.reshape(*psi.shape[:-1], self.heads, -1)
            psi = nn.functional.layer_norm(blocks, (blocks.shape[-1],)).reshape(psi.shape)
        elif self.normalize:
            psi = nn.functional.layer_norm(psi, (psi.shape[-1],))
        return psi, self._known(state, action, next_state, psi.dtype)

    def _known(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        next_state: torch.Tensor,
        dtype: torch.dtype,
    ) -> torch.Tensor:
        """The known part of ``Q`` in ``dtype``: ``c r(s, a)``, plus ``gamma c V_0(f(s, a))``
        with a value prior."""
        known = self.features.system.reward(state, action).to(dtype)
        if self.reward_scale != 1.0:
            known = known * self.reward_scale
        if self.value_prior is not None:
            prior = self.value_prior(next_state).to(dtype)
            known = known + prior * (self.discount * self.reward_scale)
        return known

    def head_values(
        self, psi: torch.Tensor, reward: torch.Tensor, params: TensorDictBase
    ) -> torch.Tensor:
        """``Q`` of the ``N`` heads stacked in ``params`` on embedded inputs: ``[N, *B]``.

        ``params`` has this module's parameter structure with a leading ensemble dimension
        ``N`` (as made by ``LossModule.convert_to_functional(..., expand_dim=N)``).
        """
        weight, bias = self._head_weights(params)
        flat = psi.reshape(-1, psi.shape[-1])
        if self.heads == 1:
            q = torch.addmm(bias.transpose(0, 1), flat, weight.transpose(0, 1))  # [B, N]
        else:
            if weight.shape[0] != self.heads:
                raise ValueError(
                    f"{weight.shape[0]} heads given for a critic of {self.heads} feature blocks."
                )
            blocks = flat.reshape(flat.shape[0], self.heads, -1)  # [B, N, m / N]
            q = torch.einsum("bnk,nk->bn", blocks, weight) + bias.transpose(0, 1)
        q = torch.addcmul(reward.reshape(-1, 1), q, q.new_tensor(self.discount))
        return q.transpose(0, 1).reshape(weight.shape[0], *psi.shape[:-1])

    def _head_weights(self, params: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(w * g * scale [N, m], b [N, 1])``: the heads with the gain and scale folded in."""
        weight = params.get(("head", "weight"))[:, 0]  # [N, m]
        bias = params.get(("head", "bias"))  # [N, 1]
        if self.normalize:
            weight = weight * params.get("gain")
        if self.scale != 1.0:
            weight = weight * self.scale
        return weight, bias

    @torch.no_grad()
    def set_head_weights(
        self, params: TensorDictBase, weight: torch.Tensor, bias: torch.Tensor
    ) -> None:
        """Writes heads given as :meth:`_head_weights` returns them (``w * g * scale``
        ``[N, m]``, ``b`` ``[N, 1]``) into the stacked ``params`` in place: the gain and the
        scale are divided out of ``w`` (the gain is left as it is)."""
        target_weight = params.get(("head", "weight"))  # [N, 1, m]
        target_bias = params.get(("head", "bias"))  # [N, 1]
        if weight.shape != (target_weight.shape[0], target_weight.shape[-1]):
            raise ValueError(
                f"weight must have shape {(target_weight.shape[0], target_weight.shape[-1])}, "
                f"got {tuple(weight.shape)}."
            )
        fold = weight.new_full((weight.shape[-1],), self.scale)
        if self.normalize:
            fold = fold * params.get("gain").to(weight.dtype)
        target_weight.copy_((weight / fold).unsqueeze(1).to(target_weight.dtype))
        target_bias.copy_(bias.reshape(target_bias.shape).to(target_bias.dtype))

    def values(
        self, state: torch.Tensor, action: torch.Tensor, params: TensorDictBase
    ) -> torch.Tensor:
        """``Q`` of the ``N`` heads stacked in ``params`` at ``(s, a)``: ``[N, *B]``.

        When :attr:`fused`, through
        :func:`~sdec_trl.modules.fourier_heads.normalized_fourier_heads`, which never writes
        the ``[B, m]`` features (the same values up to rounding); otherwise :meth:`embed`
        then :meth:`head_values`.
        """
        if not self.fused:
            psi, reward = self.embed(state, action)
            return self.head_values(psi, reward, params)
        features = self.features
        next_state, z = features.next_state_and_point(state, action)
        weight, bias = self._head_weights(params)
        u = normalized_fourier_heads(
            z.to(features.omega.dtype), features.omega, features.phase, weight, bias[:, 0]
        )
        known = self._known(state, action, next_state, u.dtype)
        return (known.unsqueeze(-1) + self.discount * u).movedim(-1, 0)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        psi, reward = self.embed(state, action)
        if self.heads > 1:
            psi = psi[..., : self.head.in_features]
        if self.normalize:
            psi = psi * self.gain
        if self.scale != 1.0:
            psi = psi * self.scale
        return reward.unsqueeze(-1) + self.discount * self.head(psi)

    def ensemble_forward(
        self, state: torch.Tensor, action: torch.Tensor, params: TensorDictBase
    ) -> torch.Tensor:
        """``Q`` of ``N`` heads stacked in ``params``, one feature evaluation: ``[N, *B, 1]``."""
        return self.values(state, action, params).unsqueeze(-1)
