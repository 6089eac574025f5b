r"""Linear heads on layer-normalised random features, without the ``[B, m]`` feature matrix.

The practical SDEC critic (the paper's "Simulations" section; :class:`SpectralCritic` with
``normalize=True``) evaluates, per sample and head ``h``,

.. math::

    u_h(z) = \sum_j W_{hj}\,\mathrm{LN}(\psi(z))_j + b_h, \qquad
    \psi_j(z) = \cos(\omega_j^\top z + \phi_j), \qquad
    \mathrm{LN}(\psi)_j = \frac{\psi_j - \mu}{\sqrt{v + \epsilon}},

with ``mu`` and ``v`` the mean and (biased) variance of ``psi(z)`` over its ``m`` entries
(``torch.nn.functional.layer_norm`` without an affine part; the learnable gain and the fixed
scale are folded into ``W``). Written as ``mu``, ``v`` and ``A_h = sum_j W_hj psi_j``,

.. math::

    u_h = \frac{A_h - \mu S_h}{\sqrt{v + \epsilon}} + b_h, \qquad S_h = \sum_j W_{hj},

every output is a reduction over ``j``: :func:`normalized_fourier_heads` computes it in one
pass over the features (inductor fuses the projection, the sine and the three reductions into
one loop) and writes only ``[B, N]``. Its backward pass recomputes the features instead of
reading them back: the gradient in ``z`` (the actor's path through ``f(s, a)``) is another
row reduction, the gradient in ``W`` one product of the recomputed features with ``[B, N]``.
At the paper's drone setting (``m = 4096``, batch 1024) the feature matrix is 16 MB per pass,
and the passes the LayerNorm, the head and their backward would make over it are what the
SAC update spends its time on (benchmarks/RESULTS.md, issue 15).
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from sdec_trl.transforms.random_fourier import fourier_argument

__all__ = ["normalized_fourier_heads"]

#: the LayerNorm's epsilon (``torch.nn.functional.layer_norm``'s default)
LAYER_NORM_EPS = 1e-5


def _row_dot(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``x @ weight.T`` (``[B, m] x [N, m] -> [B, N]``) as ``N`` fused row reductions when
    compiling (no ``[B, m]`` operand is written), a GEMM in eager mode."""
    if torch.compiler.is_compiling():
        return torch.stack([(x * weight[h]).sum(-1) for h in range(weight.shape[0])], -1)
    return x @ weight.transpose(0, 1)


def _statistics(arg: torch.Tensor, weight: torch.Tensor):
    psi = arg.sin()
    m = psi.shape[-1]
    mean = psi.sum(-1) / m
    var = ((psi * psi).sum(-1) / m - mean * mean).clamp_min(0.0)
    return mean, torch.rsqrt(var + LAYER_NORM_EPS), _row_dot(psi, weight)


class _NormalizedFourierHeads(torch.autograd.Function):
    @staticmethod
    def forward(ctx, z, omega, phase, weight, bias):
        mean, rstd, a = _statistics(fourier_argument(z, omega, phase), weight)
        out = rstd[:, None] * (a - mean[:, None] * weight.sum(-1)) + bias
        ctx.save_for_backward(z, omega, phase, weight, mean, rstd, a)
        return out

    @staticmethod
    @once_differentiable  # the saved statistics carry no graph: no double backward
    def backward(ctx, grad):
        z, omega, phase, weight, mean, rstd, a = ctx.saved_tensors
        grad_z = grad_weight = grad_bias = None
        coef = grad * rstd[:, None]  # d loss / d A_h, [B, N]
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[3]:
            arg = fourier_argument(z, omega, phase)
            psi = arg.sin()  # recomputed once for both gradients
        if ctx.needs_input_grad[3]:  # sum_b coef_bh (psi_bj - mean_b)
            grad_weight = coef.transpose(0, 1) @ psi - (coef * mean[:, None]).sum(0)[:, None]
        if ctx.needs_input_grad[4]:
            grad_bias = grad.sum(0)
        if ctx.needs_input_grad[0]:
            m = omega.shape[-1]
            sums = weight.sum(-1)
            d_mean = -(coef * sums).sum(-1)
            d_rstd = (grad * (a - mean[:, None] * sums)).sum(-1)
            d_var = -0.5 * rstd**3 * d_rstd
            d_mean = d_mean - 2.0 * mean * d_var
            # d loss / d psi_bj = sum_h coef_bh W_hj + d_mean_b / m + 2 d_var_b psi_bj / m
            d_psi = coef[:, :1] * weight[0]
            for h in range(1, weight.shape[0]):
                d_psi = d_psi + coef[:, h : h + 1] * weight[h]
            d_psi = d_psi + (d_mean / m)[:, None] + (2.0 / m) * d_var[:, None] * psi
            grad_z = _row_dot(d_psi * arg.cos(), omega)
        return grad_z, None, None, grad_weight, grad_bias


def normalized_fourier_heads(
    z: torch.Tensor, omega: torch.Tensor, phase: torch.Tensor, weight: torch.Tensor, bias
) -> torch.Tensor:
    """``sum_j W_hj LayerNorm(cos(omega^T z + phase))_j + b_h`` for every head: ``[*B, N]``.

    Equal to ``layer_norm(cos(z @ omega + phase), (m,)) @ weight.T + bias`` (up to rounding),
    without writing the ``[B, m]`` features in the forward or the backward pass. Gradients flow
    to ``z``, ``weight`` and ``bias``; ``omega`` and ``phase`` are constants (the random
    features' buffers).

    Args:
        z: ``[*B, d]`` points (``obs(f(s, a))``).
        omega: ``[d, m]`` frequencies (bandwidth included).
        phase: ``[m]`` phases.
        weight: ``[N, m]`` head weights (gain and scale folded in).
        bias: ``[N]`` head biases.

    Examples:
        >>> import torch
        >>> from sdec_trl.modules.fourier_heads import normalized_fourier_heads
        >>> z, omega, phase = torch.randn(5, 3), torch.randn(3, 64), torch.rand(64) * 6.28
        >>> weight, bias = torch.randn(2, 64), torch.zeros(2)
        >>> psi = torch.nn.functional.layer_norm(torch.cos(z @ omega + phase), (64,))
        >>> torch.allclose(normalized_fourier_heads(z, omega, phase, weight, bias),
        ...                psi @ weight.T + bias, atol=1e-4)
        True
    """
    if omega.dim() != 2 or z.shape[-1] != omega.shape[0] or phase.shape != omega.shape[1:]:
        raise ValueError(
            f"z [*B, d], omega [d, m] and phase [m] do not match: {tuple(z.shape)}, "
            f"{tuple(omega.shape)}, {tuple(phase.shape)}."
        )
    if weight.dim() != 2 or weight.shape[1] != omega.shape[1]:
        raise ValueError(
            f"weight must be [N, m = {omega.shape[1]}], got shape {tuple(weight.shape)}."
        )
    batch = z.shape[:-1]
    out = _NormalizedFourierHeads.apply(z.reshape(-1, z.shape[-1]), omega, phase, weight, bias)
    return out.reshape(*batch, weight.shape[0])
