"""Linear-quadratic regulator about a system's target equilibrium.

The noise-free dynamics are linearised at the target ``(x*, u*)`` by autograd and the stage cost
``c = -r`` is expanded to second order there (:mod:`sdec_trl.baselines.expansion`):

.. math::

    e_{t+1} = A e_t + B v_t, \\qquad
    c \\approx e^T Q e + 2 e^T N v + v^T R v, \\qquad e = x \\ominus x^*,\\ v = u - u^*,

with ``Q = c_xx / 2``, ``R = c_uu / 2``, ``N = c_xu / 2`` (plus optional diagonal weights where
the reward leaves a coordinate or the action unweighted), and ``x ⊖ x*`` the
:meth:`~sdec_trl.ControlSystem.state_error` (angle differences wrapped). The infinite-horizon
undiscounted problem is solved by the discrete algebraic Riccati equation (DARE)

.. math::

    P = Q + A^T P A - (A^T P B + N)(R + B^T P B)^{-1}(B^T P A + N^T),

giving the optimal cost-to-go ``V(e) = e^T P e`` and the feedback ``v = -K e`` with
``K = (R + B^T P B)^{-1}(B^T P A + N^T)``. The policy clips ``u* - K e`` to the action box.

The DARE is solved by the structure-preserving doubling algorithm (Chu, Fan and Lin, 2005,
"A structure-preserving doubling algorithm for continuous-time algebraic Riccati equations",
and its discrete-time form in Lin and Xu, 2006), batched torch code that converges
quadratically; the tests check it against ``scipy.linalg.solve_discrete_are``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from sdec_trl.baselines.expansion import expand_cost, linearize_dynamics
from sdec_trl.checks import check_real
from sdec_trl.modules.value_prior import QuadraticValuePrior
from sdec_trl.systems import ControlSystem

__all__ = [
    "LQRFeedback",
    "LinearQuadraticModel",
    "linear_quadratic_model",
    "lqr_gain",
    "lqr_value_prior",
    "make_lqr_policy",
    "solve_dare",
]

Tensor = torch.Tensor


def solve_dare(
    A: Tensor,
    B: Tensor,
    Q: Tensor,
    R: Tensor,
    N: Tensor | None = None,
    *,
    max_iter: int = 60,
    tol: float = 1e-12,
) -> Tensor:
    """Stabilising solution ``P`` of the discrete algebraic Riccati equation, by doubling.

    Solves ``P = Q + A^T P A - (A^T P B + N)(R + B^T P B)^{-1}(B^T P A + N^T)`` (the same
    equation and argument order as ``scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)``), batched
    over leading dimensions. A cross term ``N`` is removed first by the change of variable
    ``v = w - R^{-1} N^T e``: ``A <- A - B R^{-1} N^T``, ``Q <- Q - N R^{-1} N^T``. Then the
    structure-preserving doubling iteration

    .. math::

        W_k = I + G_k H_k,\\quad A_{k+1} = A_k W_k^{-1} A_k,\\quad
        G_{k+1} = G_k + A_k W_k^{-1} G_k A_k^T,\\quad H_{k+1} = H_k + A_k^T H_k W_k^{-1} A_k,

    from ``A_0 = A``, ``G_0 = B R^{-1} B^T``, ``H_0 = Q`` converges quadratically to
    ``H_k -> P`` when ``(A, B)`` is stabilisable and the cost detectable.

    Args:
        A (Tensor): ``[*, n, n]``. B (Tensor): ``[*, n, m]``.
        Q (Tensor): ``[*, n, n]``, symmetric positive semi-definite.
        R (Tensor): ``[*, m, m]``, symmetric positive definite.
        N (Tensor, optional): the cross weight ``[*, n, m]``.
        max_iter (int): doubling steps (each doubles the horizon: 60 is ``2^60`` steps).
        tol (float): relative change of ``H`` below which the iteration stops.

    Raises:
        ValueError: if ``R`` is not positive definite, or the iteration does not converge to a
            finite solution (no stabilising solution: ``(A, B)`` not stabilisable or a mode
            that is neither stable nor seen by the cost).

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.lqr import solve_dare
        >>> A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float64)  # double integrator
        >>> B = torch.tensor([[0.0], [0.1]], dtype=torch.float64)
        >>> P = solve_dare(A, B, torch.eye(2, dtype=torch.float64), torch.eye(1, dtype=torch.float64))
        >>> K = torch.linalg.solve(torch.eye(1, dtype=torch.float64) + B.T @ P @ B, B.T @ P @ A)
        >>> bool(torch.linalg.eigvals(A - B @ K).abs().max() < 1)
        True
    """
    R = 0.5 * (R + R.transpose(-1, -2))
    chol, info = torch.linalg.cholesky_ex(R)
    if bool((info != 0).any()):
        raise ValueError(
            "R (the action weight of the quadratic cost) must be positive definite; the reward "
            "has no (or negative) curvature in the action here: add an action cost."
        )
    if N is not None:
        RinvNt = torch.cholesky_solve(N.transpose(-1, -2), chol)
        A = A - B @ RinvNt
        Q = Q - N @ RinvNt
    Ak = A
    Gk = B @ torch.cholesky_solve(B.transpose(-1, -2), chol)
    Hk = 0.5 * (Q + Q.transpose(-1, -2))
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    converged = False
    for _ in range(max_iter):
        W = eye + Gk @ Hk
        WinvA = torch.linalg.solve(W, Ak)
        WinvG = torch.linalg.solve(W, Gk)
        H_next = Hk + Ak.transpose(-1, -2) @ Hk @ WinvA
        Gk = Gk + Ak @ WinvG @ Ak.transpose(-1, -2)
        Ak = Ak @ WinvA
        H_next = 0.5 * (H_next + H_next.transpose(-1, -2))
        Gk = 0.5 * (Gk + Gk.transpose(-1, -2))
        if not bool(torch.isfinite(H_next).all()):
            break
        change = (H_next - Hk).abs().amax((-1, -2)) / H_next.abs().amax((-1, -2)).clamp_min(1e-300)
        Hk = H_next
        if bool((change <= tol).all()):
            converged = True
            break
    message = (
        "the Riccati equation has no stabilising solution ({}): (A, B) must be stabilisable "
        "and every unstable or marginally stable mode must be weighted by the cost; add a state "
        "cost on the unweighted coordinates."
    )
    if not converged:
        raise ValueError(message.format("the doubling iteration did not converge"))
    # the doubling converges to the maximal solution, which is stabilising only if one exists
    # (A and Q here are those of the problem without cross term: the same closed loop)
    gain = torch.linalg.solve(R + B.transpose(-1, -2) @ Hk @ B, B.transpose(-1, -2) @ Hk @ A)
    radius = torch.linalg.eigvals(A - B @ gain).abs().amax(-1)
    if bool((radius >= 1.0 - 1e-9).any()):
        raise ValueError(
            message.format(f"the closed loop has spectral radius {radius.max().item():.6g} >= 1")
        )
    return Hk


def lqr_gain(A: Tensor, B: Tensor, R: Tensor, P: Tensor, N: Tensor | None = None) -> Tensor:
    """The optimal feedback ``K = (R + B^T P B)^{-1}(B^T P A + N^T)``, so that ``v = -K e``."""
    rhs = B.transpose(-1, -2) @ P @ A
    if N is not None:
        rhs = rhs + N.transpose(-1, -2)
    return torch.linalg.solve(R + B.transpose(-1, -2) @ P @ B, rhs)


def _diagonal_weight(value, length: int, name: str, like: Tensor) -> Tensor:
    if value is None:
        return torch.zeros(length, length, dtype=like.dtype, device=like.device)
    try:
        vec = torch.as_tensor(value, dtype=like.dtype).to(like.device).reshape(-1)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name} must be a number or {length} numbers, got {value!r}.") from err
    if vec.numel() == 1:
        vec = vec.expand(length)
    if vec.numel() != length or not bool(torch.isfinite(vec).all()) or bool((vec < 0).any()):
        raise ValueError(
            f"{name} must be a non-negative number or {length} non-negative numbers (one per "
            f"coordinate), got {value!r}."
        )
    return torch.diag(vec)


@dataclass
class LinearQuadraticModel:
    """The linear-quadratic approximation of a system about its target ``(x*, u*)``.

    Attributes:
        A, B: dynamics Jacobians ``[n, n]``, ``[n, m]``.
        Q, R, N: quadratic cost weights ``[n, n]``, ``[m, m]``, ``[n, m]`` (cost per step
            ``e^T Q e + 2 e^T N v + v^T R v``), including any added diagonal weights.
        P: the DARE solution (cost-to-go ``e^T P e``); K: the gain ``[m, n]``.
        target_state, target_action: ``x*`` and ``u*``.
    """

    A: Tensor
    B: Tensor
    Q: Tensor
    R: Tensor
    N: Tensor
    P: Tensor
    K: Tensor
    target_state: Tensor
    target_action: Tensor

    def value(self, error: Tensor) -> Tensor:
        """The LQR cost-to-go ``e^T P e`` of state errors ``[*B, n]``."""
        return torch.einsum("...i,ij,...j->...", error, self.P.to(error), error)


def linear_quadratic_model(
    system: ControlSystem,
    *,
    state_cost: float | Sequence[float] | None = None,
    action_cost: float | Sequence[float] | None = None,
    dtype: torch.dtype = torch.float64,
) -> LinearQuadraticModel:
    """Linearises ``system`` at its target, expands its cost and solves the DARE.

    Args:
        system (ControlSystem): a system with ``target_state`` and ``target_action``.
        state_cost (float or sequence of float, optional): added to the diagonal of ``Q``
            (per coordinate, or one number for all). Needed when the reward does not weigh a
            coordinate whose mode is not stable (the cart-pole's cart position).
        action_cost (float or sequence of float, optional): added to the diagonal of ``R``.
            Needed when the reward has no action term (cart-pole, quadrotor).
        dtype (torch.dtype): the precision of the computation (float64 by default).

    Raises:
        ValueError: if the system has no target equilibrium, or the Riccati equation has no
            stabilising solution with these weights.

    Examples:
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.lqr import linear_quadratic_model
        >>> model = linear_quadratic_model(make_system("pendubot"))
        >>> model.K.shape, bool(torch.linalg.eigvals(model.A - model.B @ model.K).abs().max() < 1)
        (torch.Size([1, 4]), True)
    """
    if not isinstance(system, ControlSystem):
        raise ValueError(f"system must be a sdec_trl.ControlSystem, got {type(system).__name__}.")
    system.require_target("the LQR model")
    x_star = system.target_state.to(dtype)
    u_star = system.target_action.to(dtype)
    with torch.no_grad():
        A, B = linearize_dynamics(system, x_star, u_star)
        cost = expand_cost(system, x_star, u_star)
    n, m = system.state_dim, system.action_dim
    Q = 0.5 * cost.c_xx + _diagonal_weight(state_cost, n, "state_cost", A)
    R = 0.5 * cost.c_uu + _diagonal_weight(action_cost, m, "action_cost", A)
    N = 0.5 * cost.c_ux.transpose(-1, -2)
    try:
        P = solve_dare(A, B, Q, R, N)
    except ValueError as err:
        raise ValueError(
            f"LQR about the target of system {system.name!r} failed: {err} (state_cost="
            f"{state_cost!r}, action_cost={action_cost!r})"
        ) from err
    K = lqr_gain(A, B, R, P, N)
    return LinearQuadraticModel(A, B, Q, R, N, P, K, x_star, u_star)


class LQRFeedback(nn.Module):
    """The clipped linear feedback ``u = clip(u* - K (x ⊖ x*), low, high)``.

    A plain module from ``state`` to ``action``; :func:`make_lqr_policy` wraps it in a
    ``TensorDictModule``. The gain and the target are buffers (moved by ``.to(device)``); the
    output has the dtype and device of the input state.

    Args:
        system (ControlSystem): gives the action box and the angle-aware state error.
        gain (Tensor): ``K`` of shape ``[action_dim, state_dim]``.
        target_state (Tensor): ``x*``; target_action (Tensor): ``u*``.
    """

    def __init__(
        self, system: ControlSystem, gain: Tensor, target_state: Tensor, target_action: Tensor
    ) -> None:
        super().__init__()
        self.system = system
        self.register_buffer("gain", gain.detach().clone())
        self.register_buffer("target_state", target_state.detach().clone())
        self.register_buffer("target_action", target_action.detach().clone())
        self.register_buffer("action_low", system.action_low.to(gain))
        self.register_buffer("action_high", system.action_high.to(gain))

    def forward(self, state: Tensor) -> Tensor:
        error = self.system.state_error(state.to(self.gain), self.target_state)
        action = self.target_action - error @ self.gain.transpose(-1, -2)
        action = torch.clamp(action, self.action_low, self.action_high)
        return action.to(state.dtype)


def make_lqr_policy(
    system: ControlSystem,
    *,
    state_cost: float | Sequence[float] | None = None,
    action_cost: float | Sequence[float] | None = None,
) -> TensorDictModule:
    """The LQR policy about ``system``'s target: a ``TensorDictModule`` ``state -> action``.

    Args:
        system (ControlSystem): a system with a target equilibrium.
        state_cost, action_cost: extra diagonal weights, see :func:`linear_quadratic_model`.

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.lqr import make_lqr_policy
        >>> policy = make_lqr_policy(make_system("pendulum"))
        >>> td = TensorDict({"state": torch.tensor([[0.0, 0.0], [2 * math.pi - 0.1, 0.0]])}, [2])
        >>> policy(td)["action"][:, 0] > torch.tensor([-1e-6, 0.0])  # pushes back up
        tensor([True, True])
    """
    model = linear_quadratic_model(system, state_cost=state_cost, action_cost=action_cost)
    module = LQRFeedback(system, model.K, model.target_state, model.target_action)
    policy = TensorDictModule(module, in_keys=["state"], out_keys=["action"])
    policy.model = model
    return policy


def lqr_value_prior(
    system: ControlSystem,
    *,
    gamma: float | None = None,
    state_cost: float | Sequence[float] | None = None,
    action_cost: float | Sequence[float] | None = None,
    floor: float | None = None,
):
    """The discounted LQR cost-to-go about ``system``'s target as a critic's value prior.

    Solves the DARE of the discounted problem (``A, B`` scaled by ``sqrt(gamma)``, the same
    ``Q, R, N`` as :func:`linear_quadratic_model`), so ``V_0(e) = -e^T P_gamma e`` satisfies
    the discounted Bellman equation of the linear-quadratic approximation exactly, and returns
    it as a :class:`~sdec_trl.modules.value_prior.QuadraticValuePrior` (the spectral critic's
    ``value_prior``).

    Args:
        system (ControlSystem): a system with ``target_state`` and ``target_action``.
        gamma (float, optional): the discount; defaults to the system's.
        state_cost, action_cost: extra diagonal weights, see :func:`linear_quadratic_model`
            (the library's LQR controller uses its system's defaults,
            :data:`sdec_trl.baselines.DEFAULT_OPTIONS`).
        floor (float, optional): clip ``V_0`` below at this value (see
            :class:`~sdec_trl.modules.value_prior.QuadraticValuePrior`).

    Raises:
        ValueError: as :func:`linear_quadratic_model`, or for ``gamma`` outside ``(0, 1]``.

    Examples:
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.lqr import lqr_value_prior
        >>> prior = lqr_value_prior(make_system("pendulum"))
        >>> prior.P.shape, bool(prior(prior.target_state.unsqueeze(0)) == 0)
        (torch.Size([2, 2]), True)
    """
    gamma = system.gamma if gamma is None else gamma
    check_real("gamma", gamma, low=0.0, high=1.0, low_open=True)
    model = linear_quadratic_model(system, state_cost=state_cost, action_cost=action_cost)
    root = gamma**0.5
    try:
        P = solve_dare(root * model.A, root * model.B, model.Q, model.R, model.N)
    except ValueError as err:
        raise ValueError(
            f"the discounted LQR of system {system.name!r} (gamma={gamma}) failed: {err}"
        ) from err
    return QuadraticValuePrior(system, P, model.target_state, floor=floor)
