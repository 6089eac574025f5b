r"""Box-constrained linear MPC on a lifted Koopman model: the controller of the DKUC baseline.

The cost is quadratic in the decoded observation and the action about the system's goal,

.. math::

    c(o, a) = (o - o^*)^T Q (o - o^*) + (a - a^*)^T R (a - a^*), \qquad
    Q = \mathrm{diag}(q),\ R = \mathrm{diag}(r),\ q, r \ge 0,

fitted to the system's reward by non-negative least squares, ``-r(s, a) ≈ k + c(obs(s), a)``,
on visited states (:func:`fit_quadratic_cost`; the built-in rewards are quadratic in the
observation, or nearly so: ``theta^2 ≈ 2 - 2 cos theta``). Over a receding horizon ``H`` the
lifted model ``z_{k+1} = A z_k + B u_k + c`` (:class:`~sdec_trl.modules.KoopmanModel`) makes
the predicted, normalised observations affine in the stacked actions ``U``:

.. math::

    X = \Phi z_0 + \kappa + G U, \qquad G_{kj} = C A^{k-j} B\ (j \le k),

so the plan is the box-constrained QP (condensed form)

.. math::

    \min_U\ \tfrac12 U^T \mathcal H U + (F z_0 + g_0)^T U \quad\text{s.t.}\quad
    u_{low} \le u_j \le u_{high},

with ``\mathcal H = 2 (G^T W G + \tilde R)``; ``\mathcal H``, ``F`` and ``g_0`` depend on the
model and the cost only and are computed once (:meth:`LinearMPC.refresh`); each control step
solves one batched QP (:func:`~sdec_trl.baselines.box_qp.box_qp`, projected Newton, started
from the clipped unconstrained solution) and applies its first action.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from sdec_trl.baselines.box_qp import box_qp
from sdec_trl.checks import check_int, check_nonnegative, check_positive
from sdec_trl.modules.koopman import KoopmanModel
from sdec_trl.systems import ControlSystem

__all__ = ["LinearMPC", "QuadraticCost", "angle_pairs", "fit_quadratic_cost"]

Tensor = torch.Tensor


class QuadraticCost(nn.Module):
    """``c(o, a) = sum_i q_i (o_i - o*_i)^2 + sum_j r_j (a_j - a*_j)^2`` (diagonal weights).

    Args:
        obs_weight (Tensor): ``q``, ``[obs_dim]``, non-negative.
        action_weight (Tensor): ``r``, ``[action_dim]``, positive.
        obs_reference (Tensor): ``o*``, ``[obs_dim]``.
        action_reference (Tensor): ``a*``, ``[action_dim]``.

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.koopman_mpc import QuadraticCost
        >>> cost = QuadraticCost(torch.ones(2), torch.ones(1), torch.zeros(2), torch.zeros(1))
        >>> cost(torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0]]))
        tensor([14.])
    """

    def __init__(
        self,
        obs_weight: Tensor,
        action_weight: Tensor,
        obs_reference: Tensor,
        action_reference: Tensor,
    ) -> None:
        super().__init__()
        values = {
            "obs_weight": obs_weight,
            "action_weight": action_weight,
            "obs_reference": obs_reference,
            "action_reference": action_reference,
        }
        for name, value in values.items():
            value = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} must be finite, got {value.tolist()}.")
            self.register_buffer(name, value)
        if self.obs_weight.shape != self.obs_reference.shape:
            raise ValueError("obs_weight and obs_reference must have the same length.")
        if self.action_weight.shape != self.action_reference.shape:
            raise ValueError("action_weight and action_reference must have the same length.")
        if (self.obs_weight < 0).any() or (self.action_weight <= 0).any():
            raise ValueError(
                "obs_weight must be >= 0 and action_weight > 0 (a strictly convex plan), got "
                f"{self.obs_weight.tolist()} and {self.action_weight.tolist()}."
            )

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        do = observation.double() - self.obs_reference
        da = action.double() - self.action_reference
        cost = (self.obs_weight * do.square()).sum(-1) + (self.action_weight * da.square()).sum(-1)
        return cost.to(observation.dtype)


@torch.no_grad()
def fit_quadratic_cost(
    system: ControlSystem,
    state: Tensor,
    action: Tensor,
    *,
    obs_weight: float | Sequence[float] = 0.0,
    min_action_weight: float = 1e-4,
) -> tuple[QuadraticCost, float]:
    """The diagonal quadratic cost closest to ``-reward`` on the given samples.

    Solves ``min_{q, r >= 0, k} sum_i (k + c(obs(s_i), a_i) + r(s_i, a_i))^2`` (non-negative
    least squares, as a box QP) about the system's target ``o* = obs(target_state)``,
    ``a* = target_action``, with one weight shared by the (cos, sin) coordinates of each angle
    (:func:`angle_pairs`); then adds ``obs_weight`` to ``q`` (a cost the reward lacks, e.g. on
    the cart's position, which the cart-pole's reward leaves free until it fails) and floors
    ``r`` at ``min_action_weight``.

    Args:
        system (ControlSystem): the system (its reward, observation map and target).
        state (Tensor): visited states ``[N, state_dim]``; action (Tensor): ``[N, action_dim]``.
        obs_weight (float or sequence of float, optional): added to ``q``. Defaults to 0.
        min_action_weight (float, optional): floor of ``r`` (> 0). Defaults to 1e-4.

    Returns:
        ``(cost, rmse)``: the cost and the root-mean-square residual of the fit.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.koopman_mpc import fit_quadratic_cost
        >>> system = make_system("quadrotor2d")  # its reward is quadratic in the observation
        >>> g = torch.Generator().manual_seed(0)
        >>> s = system.sample_initial_state(512, g) + torch.randn(512, 6, generator=g)
        >>> a = torch.rand(512, 2, generator=g) * 2 - 1
        >>> cost, rmse = fit_quadratic_cost(system, s, a)
        >>> cost.obs_weight.round(decimals=4).tolist(), rmse < 1e-6
        ([1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], True)
    """
    system.require_target("fit_quadratic_cost (the cost is fitted about the target)")
    check_positive("min_action_weight", min_action_weight)
    state = state.reshape(-1, system.state_dim)
    action = action.reshape(-1, system.action_dim)
    target = system.target_state.to(state)
    o_ref = system.observe(target[None])[0].double()
    a_ref = system.target_action.to(state.device).double()
    obs = system.observe(state).double()
    act = system.clip_action(action).double()
    y = -system.reward(state, action).double().reshape(-1)
    # one weight per coordinate, except that the (cos, sin) pair of an angle shares one:
    # q |(cos, sin) - (cos*, sin*)|^2 = 2 q (1 - cos(theta - theta*)), about q theta^2 near the
    # goal and increasing all the way round (with free weights a fit over the whole circle can
    # put all on cos, whose square is flat, theta^4 / 4, at the goal)
    pairs = angle_pairs(obs)
    group = list(range(obs.shape[-1]))
    for i, j in pairs:
        group[j] = i
    groups = sorted(set(group))
    sq = (obs - o_ref).square()
    obs_cols = torch.stack(
        [sum(sq[:, k] for k in range(len(group)) if group[k] == g_) for g_ in groups], -1
    )
    X = torch.cat([obs_cols, (act - a_ref).square(), torch.ones_like(y)[:, None]], -1)
    scale = X.abs().amax(0).clamp_min(1e-12)  # column scaling for the conditioning
    Xs = X / scale
    n = X.shape[0]
    H = Xs.T @ Xs / n
    H = H + 1e-10 * torch.eye(H.shape[0], dtype=H.dtype, device=H.device)
    g = -(Xs.T @ y) / n
    k = X.shape[1]
    lower = torch.zeros(k, dtype=torch.float64, device=H.device)
    lower[-1] = -torch.inf
    upper = torch.full((k,), torch.inf, dtype=torch.float64, device=H.device)
    w, _ = box_qp(H, g, lower, upper, max_iter=200, tol=1e-14)
    w = w / scale
    rmse = float((X @ w - y).square().mean().sqrt())
    n_obs, n_groups = system.obs_dim, len(groups)
    extra = torch.as_tensor(obs_weight, dtype=torch.float64).expand(n_obs)
    if (extra < 0).any() or not bool(torch.isfinite(extra).all()):
        raise ValueError(f"obs_weight must be finite and >= 0, got {obs_weight!r}.")
    q = w[torch.tensor([groups.index(g_) for g_ in group], device=w.device)] + extra.to(w.device)
    r = w[n_groups : n_groups + system.action_dim].clamp_min(min_action_weight)
    return QuadraticCost(q, r, o_ref, a_ref), rmse


def angle_pairs(observation: Tensor, tol: float = 1e-5) -> list[tuple[int, int]]:
    """The coordinate pairs ``(i, j)`` of the observations that are an angle's (cos, sin):
    ``o_i^2 + o_j^2 = 1`` on every sample, within ``tol`` (each coordinate in one pair at most).

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.koopman_mpc import angle_pairs
        >>> t = torch.linspace(-3, 3, 50)
        >>> angle_pairs(torch.stack([t, t.cos(), t.sin(), 0.5 * t], -1))
        [(1, 2)]
    """
    flat = observation.reshape(-1, observation.shape[-1]).double()
    sq = flat.square()
    on_circle = ((sq[:, :, None] + sq[:, None, :] - 1.0).abs() <= tol).all(0)
    pairs, used = [], set()
    n = flat.shape[-1]
    for i in range(n):  # over the few coordinates, not the samples
        for j in range(i + 1, n):
            if on_circle[i, j] and i not in used and j not in used:
                pairs.append((i, j))
                used.update((i, j))
    return pairs


class LinearMPC(nn.Module):
    """Receding-horizon, box-constrained MPC on a lifted linear model (a TorchRL policy body).

    ``forward(observation) -> action``: lifts ``o``, solves the condensed QP of the module
    docstring for the whole batch at once and returns the first action. Stateless (every call
    plans from scratch, so it runs on any batch of observations, in any order). Call
    :meth:`refresh` after the model or the cost changed.

    Args:
        model (KoopmanModel): the lifted model.
        cost (QuadraticCost): the stage cost.
        action_low (Tensor): ``[action_dim]``; action_high (Tensor): ``[action_dim]``.
        horizon (int, optional): ``H``. Defaults to 30.
        terminal_weight (float, optional): multiplier of the state cost at step ``H``
            (a crude terminal cost; 1: none beyond the stage cost). Defaults to 1.
        max_iter (int, optional): projected Newton iterations per plan. Defaults to 30.

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.koopman_mpc import LinearMPC, QuadraticCost
        >>> from sdec_trl.modules import KoopmanModel
        >>> model = KoopmanModel(2, 1, lift_dim=0)  # x' = A x + B a: a double integrator
        >>> with torch.no_grad():
        ...     _ = model.A.copy_(torch.tensor([[1.0, 0.1], [0.0, 1.0]]))
        ...     _ = model.B.copy_(torch.tensor([[0.0], [0.1]]))
        >>> cost = QuadraticCost(torch.ones(2), torch.full((1,), 0.01), torch.zeros(2),
        ...                      torch.zeros(1))
        >>> mpc = LinearMPC(model, cost, torch.tensor([-1.0]), torch.tensor([1.0]), horizon=20)
        >>> a = mpc(torch.tensor([[5.0, 0.0], [0.01, 0.0]]))
        >>> a[0].item(), -1.0 < a[1].item() < 0.0  # far: at the bound; near: inside the box
        (-1.0, True)
    """

    def __init__(
        self,
        model: KoopmanModel,
        cost: QuadraticCost,
        action_low: Tensor,
        action_high: Tensor,
        *,
        horizon: int = 30,
        terminal_weight: float = 1.0,
        max_iter: int = 30,
    ) -> None:
        super().__init__()
        if not isinstance(model, KoopmanModel):
            raise ValueError(f"model must be a KoopmanModel, got {type(model).__name__}.")
        if not isinstance(cost, QuadraticCost):
            raise ValueError(f"cost must be a QuadraticCost, got {type(cost).__name__}.")
        if (
            cost.obs_weight.numel() != model.obs_dim
            or cost.action_weight.numel() != model.action_dim
        ):
            raise ValueError(
                f"the cost is for observations of width {cost.obs_weight.numel()} and actions "
                f"of width {cost.action_weight.numel()}, the model for {model.obs_dim} and "
                f"{model.action_dim}."
            )
        self.model = model
        self.cost = cost
        self.horizon = check_int("horizon", horizon)
        self.terminal_weight = check_nonnegative("terminal_weight", terminal_weight)
        self.max_iter = check_int("max_iter", max_iter)
        low = torch.as_tensor(action_low, dtype=torch.float64).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float64).reshape(-1)
        if (
            low.numel() != model.action_dim
            or high.numel() != model.action_dim
            or not (low < high).all()
        ):
            raise ValueError(
                f"action_low < action_high must hold, each of length {model.action_dim}; got "
                f"{low.tolist()} and {high.tolist()}."
            )
        self.register_buffer("lower", low.repeat(self.horizon))
        self.register_buffer("upper", high.repeat(self.horizon))
        self.refresh()

    @torch.no_grad()
    def refresh(self) -> None:
        """Recomputes ``H``, its Cholesky factor, ``F`` and ``g_0`` from the model and cost."""
        model, cost, T = self.model, self.cost, self.horizon
        A, B, c = (p.detach().double() for p in (model.A, model.B, model.c))
        n, m, nz = model.obs_dim, model.action_dim, model.lifted_dim
        dev = A.device
        powers = [torch.eye(nz, dtype=torch.float64, device=dev)]
        for _ in range(T):
            powers.append(powers[-1] @ A)
        P = torch.stack(powers)  # A^0 .. A^T, [T+1, nz, nz]
        CP = P[:, :n]  # C A^i
        M = CP[:T] @ B  # C A^i B, [T, n, m]
        k = torch.arange(T, device=dev)
        lag = k[:, None] - k[None, :]  # row step k+1, action j: C A^(k-j) B for j <= k
        G = torch.where(
            (lag >= 0)[..., None, None],
            M[lag.clamp_min(0)],
            torch.zeros((), dtype=M.dtype, device=dev),
        )
        G = G.permute(0, 2, 1, 3).reshape(T * n, T * m)
        Phi = CP[1:].reshape(T * n, nz)  # C A^(k+1)
        kappa = (torch.cumsum(P[:T], 0) @ c)[:, :n].reshape(T * n)  # C sum_{i<=k} A^i c
        # the cost on the normalised observation x = (o - mu) / sd: weights sd^2 q, goal x*
        sd, mu = model.obs_scale.double(), model.obs_loc.double()
        wx = (cost.obs_weight * sd.square()).repeat(T)
        wx[-n:] *= self.terminal_weight
        x_ref = ((cost.obs_reference - mu) / sd).repeat(T)
        wu = cost.action_weight.repeat(T)
        u_ref = cost.action_reference.repeat(T)
        GW = G.T * wx
        Hq = 2.0 * (GW @ G + torch.diag(wu))
        self.register_buffer("hessian", Hq, persistent=False)
        self.register_buffer("hessian_chol", torch.linalg.cholesky(Hq), persistent=False)
        self.register_buffer("gain", 2.0 * GW @ Phi, persistent=False)
        self.register_buffer(
            "offset", 2.0 * GW @ (kappa - x_ref) - 2.0 * wu * u_ref, persistent=False
        )

    @torch.no_grad()
    def plan(self, observation: Tensor) -> Tensor:
        """The optimal action sequence ``[*B, H, action_dim]`` from each observation."""
        batch = observation.shape[:-1]
        z0 = self.model.lift(observation.reshape(-1, self.model.obs_dim)).double()
        g = z0 @ self.gain.T + self.offset
        x0 = -torch.cholesky_solve(g[..., None], self.hessian_chol)[..., 0]
        lower = self.lower.expand_as(x0)
        upper = self.upper.expand_as(x0)
        x0 = torch.maximum(torch.minimum(x0, upper), lower)
        H = self.hessian.expand(x0.shape[0], *self.hessian.shape)
        U, _ = box_qp(H, g, lower, upper, x0, max_iter=self.max_iter)
        return U.reshape(*batch, self.horizon, self.model.action_dim)

    def forward(self, observation: Tensor) -> Tensor:
        return self.plan(observation)[..., 0, :].to(observation.dtype)
