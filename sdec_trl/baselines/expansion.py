"""Local models of a control system by automatic differentiation.

iLQR and LQR both need, along a state-action trajectory, the first-order expansion of the
noise-free dynamics and the second-order expansion of the stage cost ``c = -r`` (the reward of
this library is maximised; the controllers minimise its negative):

.. math::

    f(x + \\delta x, u + \\delta u) \\approx f(x, u) + A \\delta x + B \\delta u, \\qquad
    c(x + \\delta x, u + \\delta u) \\approx c + c_x^T \\delta x + c_u^T \\delta u
        + \\tfrac12 \\delta x^T c_{xx} \\delta x + \\delta u^T c_{ux} \\delta x
        + \\tfrac12 \\delta u^T c_{uu} \\delta u .

Both are computed for a whole batch of points at once with ``torch.func`` (``vmap`` of
``jacrev`` for the dynamics Jacobians, ``vmap`` of ``jacrev(grad)`` for the exact cost Hessian):
no Python loop over samples or time steps. ``torch.func`` transforms differentiate even under an
outer ``torch.no_grad()`` (the evaluation protocol runs policies without gradients).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import grad_and_value, jacrev, vmap

from sdec_trl.systems import ControlSystem

__all__ = ["CostExpansion", "expand_cost", "linearize_dynamics"]

Tensor = torch.Tensor


def _flatten(system: ControlSystem, state: Tensor, action: Tensor) -> tuple[Tensor, torch.Size]:
    if state.shape[-1] != system.state_dim or action.shape[-1] != system.action_dim:
        raise ValueError(
            f"expected states [..., {system.state_dim}] and actions [..., {system.action_dim}], "
            f"got {tuple(state.shape)} and {tuple(action.shape)}."
        )
    state, action = torch.broadcast_tensors(state[..., :, None], action[..., None, :])
    batch = state.shape[:-2]
    z = torch.cat([state[..., :, 0], action[..., 0, :]], -1).reshape(
        -1, system.state_dim + system.action_dim
    )
    return z, batch


def linearize_dynamics(
    system: ControlSystem, state: Tensor, action: Tensor
) -> tuple[Tensor, Tensor]:
    """Jacobians ``A = df/dx`` and ``B = df/du`` of the noise-free dynamics, batched.

    The action is clipped to the box inside :meth:`ControlSystem.dynamics`, so ``B`` is the
    derivative of the dynamics actually applied (zero columns beyond the bounds).

    Args:
        system (ControlSystem): the system whose dynamics ``f`` to differentiate.
        state (Tensor): states ``[*B, state_dim]``.
        action (Tensor): actions ``[*B, action_dim]``.

    Returns:
        ``(A, B)`` of shapes ``[*B, state_dim, state_dim]`` and ``[*B, state_dim, action_dim]``.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.expansion import linearize_dynamics
        >>> pendulum = make_system("pendulum")
        >>> A, B = linearize_dynamics(pendulum, torch.zeros(1, 2, dtype=torch.float64),
        ...                           torch.zeros(1, 1, dtype=torch.float64))
        >>> B[0, :, 0].tolist()  # theta_dot' = theta_dot + 3 u dt, theta' = theta + theta_dot' dt
        [0.0075000000000000015, 0.15000000000000002]
    """
    n = system.state_dim
    z, batch = _flatten(system, state, action)

    def f(zz: Tensor) -> Tensor:
        return system.dynamics(zz[:n], zz[n:])

    jac = vmap(jacrev(f))(z)
    jac = jac.reshape(*batch, n, n + system.action_dim)
    return jac[..., :n], jac[..., n:]


@dataclass
class CostExpansion:
    """Second-order expansion of the stage cost ``c(x, u) = -r(x, u)`` at a batch of points.

    Attributes:
        c: the cost ``[*B]``.
        c_x: ``[*B, n]``; c_u: ``[*B, m]``.
        c_xx: ``[*B, n, n]``; c_uu: ``[*B, m, m]``; c_ux: ``[*B, m, n]`` (exact Hessian blocks).
    """

    c: Tensor
    c_x: Tensor
    c_u: Tensor
    c_xx: Tensor
    c_uu: Tensor
    c_ux: Tensor


def expand_cost(system: ControlSystem, state: Tensor, action: Tensor) -> CostExpansion:
    """Value, gradient and exact Hessian of the stage cost ``c = -r`` (batched).

    Args:
        system (ControlSystem): the system whose reward ``r`` to expand.
        state (Tensor): states ``[*B, state_dim]``.
        action (Tensor): actions ``[*B, action_dim]``.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.expansion import expand_cost
        >>> pendulum = make_system("pendulum")  # c = theta^2 + 0.1 theta_dot^2 + 0.001 u^2
        >>> e = expand_cost(pendulum, torch.zeros(3, 2, dtype=torch.float64),
        ...                 torch.zeros(3, 1, dtype=torch.float64))
        >>> e.c_xx[0].diagonal().tolist(), e.c_uu[0].item()
        ([2.0, 0.2], 0.002)
    """
    n, m = system.state_dim, system.action_dim
    z, batch = _flatten(system, state, action)

    def cost(zz: Tensor) -> Tensor:
        return -system.reward(zz[:n], zz[n:])

    def grad_aux(zz: Tensor):
        g, value = grad_and_value(cost)(zz)
        return g, (g, value)

    hess, (grad, value) = vmap(jacrev(grad_aux, has_aux=True))(z)
    hess = 0.5 * (hess + hess.transpose(-1, -2))
    hess = hess.reshape(*batch, n + m, n + m)
    grad = grad.reshape(*batch, n + m)
    return CostExpansion(
        c=value.reshape(batch),
        c_x=grad[..., :n],
        c_u=grad[..., n:],
        c_xx=hess[..., :n, :n],
        c_uu=hess[..., n:, n:],
        c_ux=hess[..., n:, :n],
    )
