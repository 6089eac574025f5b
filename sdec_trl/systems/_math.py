"""Small numerical helpers shared by the built-in systems."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

Tensor = torch.Tensor

__all__ = ["rk4", "wrap_angle"]


def wrap_angle(x: Tensor) -> Tensor:
    """Wraps angles to ``[-pi, pi)`` (gymnasium's ``angle_normalize``)."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def rk4(
    deriv: Callable[[Tensor, Tensor], Tensor], x: Tensor, u: Tensor, dt: float, substeps: int = 1
) -> Tensor:
    """Classical fourth-order Runge-Kutta with the input ``u`` held over ``dt``.

    Args:
        deriv: ``x_dot = deriv(x, u)``, batched.
        x: the state at the start of the step.
        u: the (zero-order-held) input.
        dt: the step length.
        substeps: number of equal RK4 sub-steps of length ``dt / substeps``.
    """
    h = dt / substeps
    for _ in range(substeps):
        k1 = deriv(x, u)
        k2 = deriv(x + 0.5 * h * k1, u)
        k3 = deriv(x + 0.5 * h * k2, u)
        k4 = deriv(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x
