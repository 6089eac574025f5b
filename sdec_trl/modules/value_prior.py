"""A known quadratic part of the value about the goal, for the spectral critic.

The spectral critic is ``Q(s, a) = c r(s, a) + gamma (w^T psi_bar(s, a) + b)``: the reward is
exact and only the continuation value is fitted. Near a goal the optimal value is, to second
order, the discounted LQR cost-to-go of the linearised system, ``V_0(x) = -(x - x*)^T P (x -
x*)``, which the model gives before any data. With a prior the critic becomes

    Q(s, a) = c r(s, a) + gamma (c V_0(f(s, a)) + w^T psi_bar(s, a) + b),

so the features fit the residual ``V - V_0`` (small near the goal) instead of the whole value;
the Bellman targets and the fit are unchanged otherwise (benchmarks/RESULTS.md, issue 11,
finding 22: where the reward weighs the action little, a fitted value must be precise along
directions it barely varies in, and the LQR's ``P`` is exactly that part).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from sdec_trl.systems import ControlSystem

__all__ = ["QuadraticValuePrior"]


class QuadraticValuePrior(nn.Module):
    """``V_0(x) = -(x ⊖ x*)^T P (x ⊖ x*)`` on states ``[*B, n]`` (angles wrapped, ``⊖`` the
    system's :meth:`~sdec_trl.ControlSystem.state_error`): ``[*B]``.

    Args:
        system (ControlSystem): gives the state error (angle coordinates wrapped).
        P (Tensor): ``[n, n]`` symmetric positive semi-definite cost-to-go matrix.
        target_state (Tensor): ``x*``, ``[n]``.
        floor (float, optional): ``V_0`` is clipped below at this (negative) value: the
            quadratic inside the level set ``e^T P e <= -floor`` where the linearisation
            holds, flat beyond it, so states far from the goal (a fall, a swing-up) are left
            to the features. Defaults to None (no clip).

    :func:`sdec_trl.baselines.lqr.lqr_value_prior` builds it from the discounted LQR of a
    system about its goal.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.modules.value_prior import QuadraticValuePrior
        >>> system = make_system("pendulum")
        >>> prior = QuadraticValuePrior(system, torch.eye(2), system.target_state)
        >>> prior(torch.tensor([[0.0, 0.0], [0.5, -1.0], [6.2832, 0.0]])).round(decimals=3).tolist()
        [-0.0, -1.25, -0.0]
    """

    def __init__(
        self, system: ControlSystem, P: Tensor, target_state: Tensor, floor: float | None = None
    ) -> None:
        super().__init__()
        if floor is not None and not (math.isfinite(floor) and floor < 0):
            raise ValueError(f"floor must be a finite negative value (or None), got {floor!r}.")
        self.floor = None if floor is None else float(floor)
        if not isinstance(system, ControlSystem):
            raise ValueError(f"system must be a ControlSystem, got {type(system).__name__}.")
        n = system.state_dim
        P = torch.as_tensor(P, dtype=torch.float64)
        if P.shape != (n, n):
            raise ValueError(f"P must have shape ({n}, {n}), got {tuple(P.shape)}.")
        if not torch.isfinite(P).all() or not torch.allclose(P, P.T, atol=1e-8):
            raise ValueError("P must be a finite symmetric matrix.")
        if float(torch.linalg.eigvalsh(P).min()) < -1e-8 * max(1.0, float(P.abs().max())):
            raise ValueError("P must be positive semi-definite (V_0 is a cost-to-go, <= 0).")
        target = torch.as_tensor(target_state, dtype=torch.float64).reshape(-1)
        if target.shape != (n,):
            raise ValueError(f"target_state must have {n} entries, got {tuple(target.shape)}.")
        self.system = system
        self.register_buffer("P", P.to(torch.get_default_dtype()))
        self.register_buffer("target_state", target.to(torch.get_default_dtype()))

    def forward(self, state: Tensor) -> Tensor:
        error = self.system.state_error(state, self.target_state.to(state))
        value = -torch.einsum("...i,ij,...j->...", error, self.P.to(state), error)
        return value if self.floor is None else value.clamp(min=self.floor)
