"""Batched, box-constrained iterative LQR (iLQR / DDP) on a system's known dynamics.

Given initial states ``x_0`` (a batch of ``B``) and a horizon ``T``, iLQR minimises

.. math::

    J(u_{0:T}) = \\sum_{t=0}^{T-1} c(x_t, u_t) + V_T(x_T), \\qquad
    x_{t+1} = f(x_t, u_t), \\qquad l \\le u_t \\le h,

with ``c = -r`` (the evaluation return of a noise-free episode is ``-J`` when ``T`` is the
horizon and ``V_T = 0``) and an optional quadratic terminal cost
``V_T(x) = (x ⊖ x*)^T P_T (x ⊖ x*)`` (the LQR cost-to-go in receding-horizon control). One
iteration (Li and Todorov, 2004; Tassa, Erez and Todorov, 2012):

1. Expand along the current trajectory, for all ``B x T`` points at once: ``A_t, B_t`` by
   ``vmap(jacrev)``, the exact cost Hessian by ``vmap(jacfwd(grad))``
   (:mod:`sdec_trl.baselines.expansion`). Second derivatives of ``f`` are dropped (iLQR, the
   Gauss-Newton form of DDP).
2. Backward pass, ``t = T-1 .. 0``, batched over samples:
   ``Q_x = c_x + A^T V_x``, ``Q_u = c_u + B^T V_x``, ``Q_xx = c_xx + A^T V_xx A``,
   ``Q_uu = c_uu + B^T V_xx B``, ``Q_ux = c_ux + B^T V_xx A``. The control step solves the box QP
   ``min_k k^T (Q_uu + mu I) k / 2 + Q_u^T k`` s.t. ``l - u_t <= k <= h - u_t``
   (:func:`~sdec_trl.baselines.box_qp.box_qp`, box-DDP of Tassa, Mansard and Todorov, 2014) and
   the gain ``K = -(Q_uu + mu I)_{ff}^{-1} Q_{ux,f}`` acts on the free coordinates only (zero rows
   for clamped ones). Then ``V_x = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k`` and
   ``V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K``.
3. Forward pass with a line search over ``alpha in {1, 1/2, 1/4, ...}``, all step lengths rolled
   out at once (a batch of ``B x n_alpha`` trajectories):
   ``u_t = clip(ubar_t + alpha k_t + K_t (x_t ⊖ xbar_t))``. A step is accepted when the actual
   decrease is at least ``1e-4`` of the predicted one, ``alpha dV_1 + alpha^2 dV_2`` with
   ``dV_1 = sum k^T Q_u``, ``dV_2 = sum k^T Q_uu k / 2``; the best accepted step is kept.
4. Levenberg-Marquardt schedule of the regularisation ``mu``, per sample (Tassa et al., 2012):
   increased when ``Q_uu + mu I`` is not positive definite (the backward pass is redone for those
   samples) or no step is accepted, decreased after an accepted step.

Iteration stops, per sample, when the accepted decrease falls below ``tol`` (relative) or the
feed-forward step becomes negligible; the batch stops when every sample has. The model is
simulated in the dtype of the initial states (the env's), derivatives and the backward pass run
in float64.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from sdec_trl.baselines.box_qp import box_qp
from sdec_trl.baselines.expansion import expand_cost, linearize_dynamics
from sdec_trl.checks import check_int, check_nonnegative, check_positive
from sdec_trl.systems import ControlSystem

__all__ = ["ILQR", "ILQRSolution"]

Tensor = torch.Tensor


@dataclass
class ILQRSolution:
    """The result of :meth:`ILQR.solve` for a batch of ``B`` initial states.

    Attributes:
        states: the planned states ``x_0 .. x_T``, ``[B, T + 1, n]`` (dtype of ``x_0``).
        actions: the planned actions ``u_0 .. u_{T-1}`` (inside the box), ``[B, T, m]``
            (dtype of ``x_0``).
        gains: the feedback gains ``K_t`` of the last backward pass, ``[B, T, m, n]``.
        cost: the total cost ``J`` of the plan, ``[B]`` (minus the noise-free return).
        converged: whether each sample met the stopping test, ``[B]``.
        iterations: the number of iterations run.
    """

    states: Tensor
    actions: Tensor
    gains: Tensor
    cost: Tensor
    converged: Tensor
    iterations: int


def _simulation_state(x0: Tensor) -> Tensor:
    """``x0`` detached, in its own floating dtype (float64 for anything else)."""
    x0 = x0.detach()
    return x0 if x0.dtype in (torch.float32, torch.float64) else x0.to(torch.float64)


class ILQR:
    """Batched box-constrained iLQR on the noise-free dynamics of a :class:`ControlSystem`.

    Args:
        system (ControlSystem): the dynamics ``f``, reward ``r``, action box and angle-aware
            state error to plan with.
        horizon (int): planning horizon ``T`` (>= 1).
        max_iter (int, optional): iterations of :meth:`solve` unless overridden there.
            Defaults to 100.
        tol (float, optional): stop a sample when an accepted step decreases its cost by less
            than ``tol * (1 + |J|)``. Defaults to 1e-7.
        terminal_weight (Tensor, optional): ``P_T`` ``[n, n]`` of the terminal cost
            ``(x_T ⊖ x*)^T P_T (x_T ⊖ x*)``; needs the system's ``target_state``. Defaults to no
            terminal cost.
        mu_init (float, optional): initial regularisation of ``Q_uu``. Defaults to 1e-3.
        mu_min (float, optional): below this the regularisation is set to 0. Defaults to 1e-6.
        mu_max (float, optional): a sample whose regularisation exceeds this stops (no
            descent direction found). Defaults to 1e10.
        line_search_steps (int, optional): the step lengths ``1, 1/2, ..., 2^-(n-1)``.
            Defaults to 8.
        initial_policy (callable or sequence, optional): ``state -> action`` (batched,
            float64) whose closed-loop rollout on the model from ``x_0`` is the cold-start plan
            (see :meth:`cold_start`): e.g. the LQR feedback, which keeps the nominal trajectory of
            an unstable system near its equilibrium instead of letting it fall, or a
            receding-horizon iLQR, whose short-horizon plans find a swing-up where a cold
            full-horizon iLQR stalls in a local minimum. ``None`` is the constant
            :meth:`initial_actions` (the default). A sequence of them is a multi-start: every
            cold start is optimised (batched) and the best plan of each sample is kept.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.ilqr import ILQR
        >>> from sdec_trl.baselines.lqr import LQRFeedback, linear_quadratic_model
        >>> pendulum = make_system("pendulum")
        >>> x0 = torch.tensor([[-0.3, 0.0]], dtype=torch.float64)  # 17 degrees off upright
        >>> cold = ILQR(pendulum, horizon=40, max_iter=50).solve(x0)  # from u = 0: it falls...
        >>> float(cold.cost) > 100  # ...and iLQR settles in a local minimum, going round once
        True
        >>> lq = linear_quadratic_model(pendulum)
        >>> lqr = LQRFeedback(pendulum, lq.K, lq.target_state, lq.target_action)
        >>> planner = ILQR(pendulum, horizon=40, max_iter=50, initial_policy=[None, lqr])
        >>> sol = planner.solve(x0)  # multi-start: the LQR closed loop as a second start
        >>> float(sol.cost) < 1, bool(sol.actions.abs().max() <= 2.0)  # caught, inside the box
        (True, True)
    """

    def __init__(
        self,
        system: ControlSystem,
        horizon: int,
        *,
        max_iter: int = 100,
        tol: float = 1e-7,
        terminal_weight: Tensor | None = None,
        mu_init: float = 1e-3,
        mu_min: float = 1e-6,
        mu_max: float = 1e10,
        line_search_steps: int = 8,
        initial_policy: Callable | Sequence[Callable | None] | None = None,
    ) -> None:
        if not isinstance(system, ControlSystem):
            raise ValueError(
                f"system must be a sdec_trl.ControlSystem, got {type(system).__name__}."
            )
        self.system = system
        self.horizon = check_int("horizon", horizon, 1)
        self.max_iter = check_int("max_iter", max_iter, 0)
        self.tol = check_nonnegative("tol", tol)
        self.mu_init = check_nonnegative("mu_init", mu_init)
        self.mu_min = check_nonnegative("mu_min", mu_min)
        self.mu_max = check_positive("mu_max", mu_max)
        self.mu_factor = 1.6
        steps = check_int("line_search_steps", line_search_steps, 1)
        self.alphas = 0.5 ** torch.arange(steps, dtype=torch.float64)
        n = system.state_dim
        if terminal_weight is not None:
            system.require_target("terminal_weight")
            terminal_weight = torch.as_tensor(terminal_weight, dtype=torch.float64).detach()
            if tuple(terminal_weight.shape) != (n, n) or not bool(
                torch.isfinite(terminal_weight).all()
            ):
                raise ValueError(
                    f"terminal_weight must be a finite [{n}, {n}] matrix (state_dim x state_dim), "
                    f"got shape {tuple(terminal_weight.shape)}."
                )
            terminal_weight = 0.5 * (terminal_weight + terminal_weight.T)
        self.terminal_weight = terminal_weight
        starts = list(initial_policy) if isinstance(initial_policy, Sequence) else [initial_policy]
        if not starts or not all(p is None or callable(p) for p in starts):
            raise ValueError(
                "initial_policy must be None, a callable state -> action, or a non-empty "
                f"sequence of them, got {initial_policy!r}."
            )
        self.initial_policies = starts

    # ------------------------------------------------------------------ helpers
    def initial_actions(self, batch: int, *, device=None) -> Tensor:
        """The constant plan: the target action (or zero, clipped to the box) at every step."""
        system = self.system
        if system.target_action is not None:
            u = system.target_action.to(torch.float64)
        else:
            u = torch.zeros(system.action_dim, dtype=torch.float64)
        u = torch.clamp(u, system.action_low, system.action_high).to(device)
        return u.expand(batch, self.horizon, system.action_dim).clone()

    def cold_start(self, x0: Tensor, policy: Callable | None = None) -> Tensor:
        """The plan ``[B, T, m]`` of ``policy``'s closed loop from ``x0`` ``[B, n]`` (float64).

        ``policy=None`` gives the constant :meth:`initial_actions`. A policy with the attribute
        ``takes_step = True`` (the iLQR policies of :mod:`sdec_trl.baselines.mpc`) is called as
        ``policy(state, episode_step)``, with ``episode_step`` counting from 0.
        """
        if policy is None:
            return self.initial_actions(x0.shape[0], device=x0.device).to(x0.dtype)
        low, high = self._bounds(x0)
        takes_step = bool(getattr(policy, "takes_step", False))
        x, actions = x0, []
        for t in range(self.horizon):
            if takes_step:
                step = torch.full((x0.shape[0], 1), t, dtype=torch.int64, device=x0.device)
                u = policy(x, step)
            else:
                u = policy(x)
            u = torch.clamp(u.to(x0), low, high)
            actions.append(u)
            x = self.system.dynamics(x, u)
        return torch.stack(actions, 1)

    def _terminal(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Terminal cost, gradient and Hessian at ``x`` ``[*B, n]``."""
        if self.terminal_weight is None:
            zero = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
            n = x.shape[-1]
            return zero, torch.zeros_like(x), x.new_zeros(*x.shape[:-1], n, n)
        P = self.terminal_weight.to(x)
        e = self.system.state_error(x, self.system.target_state.to(x))
        Pe = e @ P
        hess = (2.0 * P).expand(*x.shape[:-1], *P.shape)
        return (Pe * e).sum(-1), 2.0 * Pe, hess

    def _bounds(self, like: Tensor) -> tuple[Tensor, Tensor]:
        return self.system.action_low.to(like), self.system.action_high.to(like)

    def _stage(self, x: Tensor, u: Tensor, alive: Tensor | None):
        """The cost of one step and the next state; with termination, the episode's alive mask.

        As in the env, a step whose next state fails costs ``-termination_reward`` (when the
        system has one) and ends the episode: later steps and the terminal cost count zero.
        """
        system = self.system
        reward = system.reward(x, u)
        x_next = system.dynamics(x, u)
        if alive is None:
            return -reward, x_next, None
        reward, failed = system.failure_step(reward, x_next)
        cost = torch.where(alive, -reward, torch.zeros_like(reward))
        return cost, x_next, alive & ~failed

    def _alive0(self, like: Tensor) -> Tensor | None:
        if not self.system.has_termination:
            return None
        return torch.ones(like.shape[:-1], dtype=torch.bool, device=like.device)

    def _terminal_cost(self, x: Tensor, alive: Tensor | None) -> Tensor:
        cost = self._terminal(x.to(torch.float64))[0]
        return cost if alive is None else torch.where(alive, cost, torch.zeros_like(cost))

    def rollout(self, x0: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Open-loop rollout of ``actions`` ``[B, T, m]`` (clipped) from ``x0`` ``[B, n]``.

        Returns the states ``[B, T + 1, n]`` and the total cost ``J`` ``[B]`` (with the
        system's termination, as the env counts it).
        """
        actions = actions.to(x0.dtype)
        low, high = self._bounds(actions)
        x = x0
        alive = self._alive0(x0)
        states = [x]
        cost = torch.zeros(x0.shape[:-1], dtype=torch.float64, device=x0.device)
        for t in range(actions.shape[-2]):
            c, x, alive = self._stage(x, torch.clamp(actions[..., t, :], low, high), alive)
            cost = cost + c.to(torch.float64)
            states.append(x)
        return torch.stack(states, -2), cost + self._terminal_cost(x, alive)

    def _live_mask(self, states: Tensor) -> tuple[Tensor, Tensor] | None:
        """Per step, whether its cost is the smooth ``-r`` (alive, not failing), and alive at T."""
        if not self.system.has_termination:
            return None
        failed = self.system.is_failure(states[:, 1:])
        alive = torch.cumprod((~failed).to(torch.int64), 1).bool()  # alive after step t
        before = torch.cat([torch.ones_like(alive[:, :1]), alive[:, :-1]], 1)
        return before & ~failed, alive[:, -1]

    # ------------------------------------------------------------------ passes
    def _backward(self, lin, cost, term, u, k_prev, mu):
        """One backward pass; returns k, K, dV1, dV2 and the mask of samples where it failed."""
        A, Bm = lin
        low, high = self._bounds(u)
        Vx, Vxx = term
        b, T, m = u.shape
        eye_m = torch.eye(m, dtype=u.dtype, device=u.device)
        k = torch.empty_like(u)
        K = u.new_empty(b, T, m, A.shape[-1])
        dV1 = u.new_zeros(b)
        dV2 = u.new_zeros(b)
        failed = torch.zeros(b, dtype=torch.bool, device=u.device)
        for t in range(T - 1, -1, -1):
            At, Bt = A[:, t], Bm[:, t]
            AtT, BtT = At.transpose(-1, -2), Bt.transpose(-1, -2)
            Qx = cost.c_x[:, t] + (AtT @ Vx[..., None])[..., 0]
            Qu = cost.c_u[:, t] + (BtT @ Vx[..., None])[..., 0]
            VxxA = Vxx @ At
            Qxx = cost.c_xx[:, t] + AtT @ VxxA
            Quu = cost.c_uu[:, t] + BtT @ Vxx @ Bt
            Qux = cost.c_ux[:, t] + BtT @ VxxA
            Quu = 0.5 * (Quu + Quu.transpose(-1, -2))
            Quu_reg = Quu + mu[:, None, None] * eye_m
            if m == 1:
                bad = ~(Quu_reg[:, 0, 0] > 0)
            else:
                bad = torch.linalg.cholesky_ex(Quu_reg)[1] != 0
            if bool(bad.any()):
                failed |= bad
                Quu_reg = torch.where(bad[:, None, None], eye_m.expand_as(Quu_reg), Quu_reg)
            ut = u[:, t]
            kt, free = box_qp(Quu_reg, Qu, low - ut, high - ut, k_prev[:, t])
            if m == 1:
                Kt = torch.where(free[..., None], -Qux / Quu_reg, torch.zeros_like(Qux))
            else:
                pair = free[..., :, None] & free[..., None, :]
                H_free = torch.where(pair, Quu_reg, torch.zeros_like(Quu_reg)) + torch.diag_embed(
                    (~free).to(u)
                )
                Kt = -torch.linalg.solve(H_free, Qux * free[..., None])
            KtT = Kt.transpose(-1, -2)
            QuuK = Quu @ Kt
            Vx = (
                Qx
                + (KtT @ (Quu @ kt[..., None]))[..., 0]
                + (KtT @ Qu[..., None])[..., 0]
                + (Qux.transpose(-1, -2) @ kt[..., None])[..., 0]
            )
            Vxx = Qxx + KtT @ QuuK + KtT @ Qux + Qux.transpose(-1, -2) @ Kt
            Vxx = 0.5 * (Vxx + Vxx.transpose(-1, -2))
            dV1 = dV1 + (kt * Qu).sum(-1)
            dV2 = dV2 + 0.5 * (kt * (Quu @ kt[..., None])[..., 0]).sum(-1)
            k[:, t] = kt
            K[:, t] = Kt
        return k, K, dV1, dV2, failed

    def _forward(self, x0, xs, us, k, K):
        """Line-search rollouts for every step length at once: ``[b, n_alpha, ...]``."""
        system = self.system
        alphas = self.alphas.to(k)
        na = alphas.numel()
        low, high = self._bounds(k)
        x = x0[:, None, :].expand(-1, na, -1)
        alive = self._alive0(x)
        b, T, m = us.shape
        new_u = us.new_empty(b, na, T, m)
        new_x = xs.new_empty(b, na, T + 1, x0.shape[-1])
        new_x[:, :, 0] = x
        cost = k.new_zeros(b, na)
        for t in range(T):
            e = system.state_error(x, xs[:, None, t]).to(k)
            u = (
                us[:, None, t].to(k)
                + alphas[:, None] * k[:, None, t]
                + (K[:, None, t] @ e[..., None])[..., 0]
            )
            u = torch.clamp(u, low, high).to(us.dtype)
            c, x, alive = self._stage(x, u, alive)
            cost = cost + c.to(k)
            new_u[:, :, t] = u
            new_x[:, :, t + 1] = x
        cost = cost + self._terminal_cost(x, alive)
        cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, math.inf))
        return new_x, new_u, cost

    # ------------------------------------------------------------------ solve
    def solve(
        self, x0: Tensor, actions: Tensor | None = None, *, max_iter: int | None = None
    ) -> ILQRSolution:
        """Optimises the plans of a batch of initial states.

        Args:
            x0 (Tensor): initial states ``[B, state_dim]``. The model is simulated (rollouts,
                line search) in ``x0``'s floating dtype, the derivatives and the backward pass
                in float64: a plan made from an env's float32 state replays on that env exactly,
                which matters for open-loop control of an unstable equilibrium, where float64
                and float32 trajectories of the same actions part within seconds.
            actions (Tensor, optional): the initial plan ``[B, T, action_dim]`` (a warm start);
                defaults to the cold start(s) of the constructor's ``initial_policy``.
            max_iter (int, optional): overrides the constructor's ``max_iter``.

        Returns:
            An :class:`ILQRSolution`: states and actions in ``x0``'s dtype, gains and costs in
            float64, on ``x0``'s device.
        """
        system = self.system
        n, m, T = system.state_dim, system.action_dim, self.horizon
        if x0.dim() != 2 or x0.shape[-1] != n:
            raise ValueError(f"x0 must have shape [batch, {n}], got {tuple(x0.shape)}.")
        iters = self.max_iter if max_iter is None else check_int("max_iter", max_iter, 0)
        x0 = _simulation_state(x0)
        B = x0.shape[0]
        if actions is None and len(self.initial_policies) > 1:
            with torch.no_grad():
                us = torch.stack([self.cold_start(x0, p) for p in self.initial_policies], 1)
            return self.solve_best_of(x0, us, max_iter=iters)
        if actions is None:
            with torch.no_grad():
                us = self.cold_start(x0, self.initial_policies[0])
        else:
            if tuple(actions.shape) != (B, T, m):
                raise ValueError(
                    f"actions must have shape [{B}, {T}, {m}] (batch, horizon, action_dim), got "
                    f"{tuple(actions.shape)}."
                )
            low, high = self._bounds(x0)
            us = torch.clamp(actions.detach().to(x0), low, high)
        return self._optimise(x0, us, iters)

    def solve_best_of(
        self, x0: Tensor, actions: Tensor, *, max_iter: int | None = None
    ) -> ILQRSolution:
        """Multi-start: optimises ``S`` initial plans per state, keeps the best of each.

        Args:
            x0 (Tensor): initial states ``[B, state_dim]``.
            actions (Tensor): initial plans ``[B, S, T, action_dim]``, optimised as one batch
                of ``B * S`` problems.
            max_iter (int, optional): overrides the constructor's ``max_iter``.
        """
        system = self.system
        n, m, T = system.state_dim, system.action_dim, self.horizon
        B = x0.shape[0]
        if actions.dim() != 4 or tuple(actions.shape[:1]) + tuple(actions.shape[2:]) != (B, T, m):
            raise ValueError(
                f"actions must have shape [{B}, S, {T}, {m}] (batch, starts, horizon, "
                f"action_dim), got {tuple(actions.shape)}."
            )
        S = actions.shape[1]
        iters = self.max_iter if max_iter is None else check_int("max_iter", max_iter, 0)
        x0 = _simulation_state(x0)
        if x0.dim() != 2 or x0.shape[-1] != n:
            raise ValueError(f"x0 must have shape [batch, {n}], got {tuple(x0.shape)}.")
        low, high = self._bounds(x0)
        us = torch.clamp(actions.detach().to(x0), low, high).reshape(B * S, T, m)
        sol = self._optimise(x0.repeat_interleave(S, 0), us, iters)
        best = sol.cost.reshape(B, S).argmin(1) + S * torch.arange(B, device=x0.device)
        return ILQRSolution(
            sol.states[best],
            sol.actions[best],
            sol.gains[best],
            sol.cost[best],
            sol.converged[best],
            sol.iterations,
        )

    def _optimise(self, x0: Tensor, us: Tensor, iters: int) -> ILQRSolution:
        B, T, m = us.shape
        n = x0.shape[-1]
        with torch.no_grad():
            xs, J = self.rollout(x0, us)
        if not bool(torch.isfinite(J).all()):
            raise ValueError("the initial plan gives a non-finite cost; check x0 and actions.")
        f64 = torch.float64
        gains = torch.zeros(B, T, m, n, dtype=f64, device=x0.device)
        k_prev = torch.zeros(B, T, m, dtype=f64, device=x0.device)
        mu = torch.full((B,), self.mu_init, dtype=f64, device=x0.device)
        dmu = torch.ones_like(mu)
        active = torch.ones(B, dtype=torch.bool, device=x0.device)
        converged = torch.zeros_like(active)
        done_iters = 0
        for _ in range(iters):
            idx = active.nonzero().flatten()
            if idx.numel() == 0:
                break
            done_iters += 1
            with torch.no_grad():
                self._iterate(idx, x0, xs, us, J, gains, k_prev, mu, dmu, active, converged)
        return ILQRSolution(xs, us, gains, J, converged, done_iters)

    def _iterate(self, idx, x0, xs, us, J, gains, k_prev, mu, dmu, active, converged) -> None:
        """One iteration for the samples ``idx``; updates the passed tensors in place."""
        x_a, u_sim, J_a = xs[idx], us[idx], J[idx]
        x64, u_a = x_a.to(torch.float64), u_sim.to(torch.float64)
        lin = linearize_dynamics(self.system, x64[:, :-1], u_a)
        cost = expand_cost(self.system, x64[:, :-1], u_a)
        _, tx, txx = self._terminal(x64[:, -1])
        live = self._live_mask(x_a)
        if live is not None:  # after a failure the episode is over: no cost, no derivatives
            step_mask, end_mask = live[0].to(u_a), live[1].to(u_a)
            for name in ("c", "c_x", "c_u", "c_xx", "c_uu", "c_ux"):
                value = getattr(cost, name)
                shape = step_mask.shape + (1,) * (value.dim() - 2)
                setattr(cost, name, value * step_mask.reshape(shape))
            tx, txx = tx * end_mask[:, None], txx * end_mask[:, None, None]
        mu_a, dmu_a = mu[idx], dmu[idx]
        # backward pass, redone with a larger mu where Q_uu + mu I is not positive definite
        k, K, dV1, dV2, failed = self._backward(lin, cost, (tx, txx), u_a, k_prev[idx], mu_a)
        for _ in range(60):
            if not bool(failed.any()):
                break
            dmu_a = torch.where(
                failed, torch.clamp(dmu_a * self.mu_factor, min=self.mu_factor), dmu_a
            )
            mu_a = torch.where(failed, torch.clamp(mu_a * dmu_a, min=max(self.mu_min, 1e-8)), mu_a)
            sub = failed.nonzero().flatten()
            sub_lin = (lin[0][sub], lin[1][sub])
            sub_cost = type(cost)(*(getattr(cost, f)[sub] for f in cost.__dataclass_fields__))
            ks, Ks, d1, d2, f2 = self._backward(
                sub_lin, sub_cost, (tx[sub], txx[sub]), u_a[sub], k_prev[idx][sub], mu_a[sub]
            )
            k[sub], K[sub], dV1[sub], dV2[sub] = ks, Ks, d1, d2
            failed = torch.zeros_like(failed)
            failed[sub] = f2
        hopeless = failed | (mu_a > self.mu_max)
        # forward pass with a parallel line search
        new_x, new_u, new_J = self._forward(x_a[:, 0], x_a, u_sim, k, K)
        alphas = self.alphas.to(new_J)
        expected = -(alphas * dV1[:, None] + alphas**2 * dV2[:, None])
        decrease = J_a[:, None] - new_J
        ok = (decrease > 0) & (decrease >= 1e-4 * expected)
        ok &= ~failed[:, None]
        best = torch.where(ok, new_J, torch.full_like(new_J, math.inf)).argmin(-1)
        accepted = ok.any(-1)
        rows = torch.arange(idx.numel(), device=idx.device)
        best_J = new_J[rows, best]
        # small feed-forward step relative to the actions: converged (Tassa et al.'s tolGrad)
        grad_small = ((k.abs() / (u_a.abs() + 1.0)).amax(-1).mean(-1) < 1e-5) & (mu_a <= 1e-5)
        small_gain = accepted & ((J_a - best_J) < self.tol * (1.0 + J_a.abs()))
        # update accepted samples
        acc = idx[accepted]
        xs[acc] = new_x[rows, best][accepted]
        us[acc] = new_u[rows, best][accepted]
        J[acc] = best_J[accepted]
        gains[idx] = K
        k_prev[idx] = torch.where(accepted[:, None, None], k, k_prev[idx])
        # Levenberg-Marquardt schedule
        down = torch.clamp(dmu_a / self.mu_factor, max=1.0 / self.mu_factor)
        up = torch.clamp(dmu_a * self.mu_factor, min=self.mu_factor)
        dmu_a = torch.where(accepted, down, up)
        mu_a = torch.where(accepted, mu_a * dmu_a, torch.clamp(mu_a * dmu_a, min=self.mu_min))
        mu_a = torch.where(mu_a < self.mu_min, torch.zeros_like(mu_a), mu_a)
        mu[idx], dmu[idx] = mu_a, dmu_a
        stop_ok = small_gain | grad_small
        converged[idx] = stop_ok
        active[idx] = ~(stop_ok | hopeless | (mu_a > self.mu_max))
