"""Batched box-constrained quadratic programs, by projected Newton.

The control step of box-constrained DDP (Tassa, Mansard and Todorov, 2014, "Control-limited
differential dynamic programming", ICRA, Algorithm 3) solves at every time step

.. math::

    \\min_{\\delta u}\\ \\tfrac12 \\delta u^T H \\delta u + g^T \\delta u
    \\quad\\text{s.t.}\\quad l \\le \\delta u \\le h,

and needs, besides the minimiser, the set of *free* coordinates (those not held at a bound by
the gradient): the feedback gain of DDP acts on the free coordinates only. This module solves a
batch of such problems at once with Bertsekas' projected Newton method (Bertsekas, 1982): the
Newton step on the free coordinates, then a projected Armijo line search (all step lengths
evaluated at once), iterated until the free set stops changing and the projected gradient
vanishes. One coordinate is solved in closed form.
"""

from __future__ import annotations

import torch

__all__ = ["box_qp"]

Tensor = torch.Tensor

_STEPS = 0.5 ** torch.arange(12, dtype=torch.float64)


def _objective(H: Tensor, g: Tensor, x: Tensor) -> Tensor:
    return 0.5 * torch.einsum("...i,...ij,...j->...", x, H, x) + (g * x).sum(-1)


def box_qp(
    H: Tensor,
    g: Tensor,
    lower: Tensor,
    upper: Tensor,
    x0: Tensor | None = None,
    *,
    max_iter: int = 50,
    tol: float = 1e-10,
) -> tuple[Tensor, Tensor]:
    """Minimises ``x^T H x / 2 + g^T x`` over the box ``lower <= x <= upper``, batched.

    Args:
        H (Tensor): ``[*B, m, m]``, symmetric positive definite.
        g (Tensor): ``[*B, m]``.
        lower (Tensor): ``[*B, m]``; upper (Tensor): ``[*B, m]``, with ``lower <= upper``.
        x0 (Tensor, optional): a warm start (projected onto the box). Defaults to 0 projected.
        max_iter (int): projected Newton iterations.
        tol (float): stop when the norm of the projected gradient falls below ``tol``.

    Returns:
        ``(x, free)``: the minimiser ``[*B, m]`` and the boolean mask ``[*B, m]`` of the free
        coordinates (not held at a bound by the gradient).

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.box_qp import box_qp
        >>> H = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=torch.float64)
        >>> g = torch.tensor([-4.0, 1.0], dtype=torch.float64)
        >>> x, free = box_qp(H, g, torch.full((2,), -1.0, dtype=torch.float64),
        ...                  torch.ones(2, dtype=torch.float64))
        >>> x.tolist(), free.tolist()  # both held at a bound by the gradient
        ([1.0, -1.0], [False, False])
        >>> x, free = box_qp(H, g, torch.full((2,), -3.0, dtype=torch.float64),
        ...                  torch.full((2,), 3.0, dtype=torch.float64))
        >>> x.round(decimals=6).tolist(), free.tolist()  # interior: the Newton point H^-1 (-g)
        ([2.571429, -2.285714], [True, True])
    """
    if H.shape[-1] == 1:
        x = torch.maximum(torch.minimum(-g / H[..., 0], upper), lower)
        unconstrained = -g / H[..., 0]
        free = (unconstrained > lower) & (unconstrained < upper)
        return x, free
    x = torch.zeros_like(g) if x0 is None else x0
    x = torch.maximum(torch.minimum(x, upper), lower)
    steps = _STEPS.to(g)
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    free = torch.ones_like(g, dtype=torch.bool)
    for _ in range(max_iter):
        grad = g + (H @ x[..., None])[..., 0]
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        proj_grad = grad * free
        if bool((proj_grad.norm(dim=-1) <= tol).all()):
            break
        pair = free[..., :, None] & free[..., None, :]
        H_free = torch.where(pair, H, torch.zeros_like(H)) + torch.diag_embed(clamped.to(H)) * eye
        step = -torch.linalg.solve(H_free, proj_grad[..., None])[..., 0]
        # projected Armijo search, all step lengths at once
        cand = x[..., None, :] + steps[:, None] * step[..., None, :]
        cand = torch.maximum(torch.minimum(cand, upper[..., None, :]), lower[..., None, :])
        f0 = _objective(H, g, x)
        fc = _objective(H[..., None, :, :], g[..., None, :], cand)
        decrease = (grad[..., None, :] * (x[..., None, :] - cand)).sum(-1)
        ok = f0[..., None] - fc >= 1e-8 * decrease
        first = torch.where(
            ok.any(-1), ok.to(torch.int64).argmax(-1), torch.zeros_like(f0, dtype=torch.int64)
        )
        chosen = torch.gather(cand, -2, first[..., None, None].expand(*first.shape, 1, x.shape[-1]))
        x = torch.where(ok.any(-1)[..., None], chosen[..., 0, :], x)
    grad = g + (H @ x[..., None])[..., 0]
    free = ~(((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0)))
    return x, free
