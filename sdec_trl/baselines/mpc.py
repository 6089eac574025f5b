"""iLQR as a TorchRL policy: an open-loop plan replayed, or receding-horizon MPC.

Both policies are plain modules ``(state, episode_step) -> action`` that
:func:`sdec_trl.baselines.make_controller` wraps in a ``TensorDictModule`` reading the env's
``"state"`` and ``"episode_step"`` (``[N, 1]`` int64, steps since the reset) and writing
``"action"``. They are stateful (they keep the current plans, one per env of the batch) and
plan lazily, when a row reaches ``episode_step == 0``: after a (partial) reset of the env the
rows that restarted are re-planned, batched, and the others keep their plans.

- :class:`OpenLoopILQR` plans once per episode from the initial state, over the whole horizon,
  and replays ``u_t`` at ``episode_step = t`` whatever the state: the iLQR the paper evaluated.
  Under noise the replayed plan drifts away from the state it was computed for.
- :class:`RecedingHorizonILQR` re-plans every ``replan_every`` steps from the current state over
  a shorter horizon, warm-started with the previous plan shifted in time and closed by its own
  feedback gains (the tail beyond the old plan is the LQR about the target when a terminal gain
  is given, else the last action held), optionally multi-started with the closed loop of a
  second policy (the LQR), and applies the time-varying feedback of the last backward pass in
  between: ``u = clip(ubar_j + K_j (x ⊖ xbar_j))``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from sdec_trl.baselines.ilqr import ILQR
from sdec_trl.checks import check_int

__all__ = ["OpenLoopILQR", "RecedingHorizonILQR"]

Tensor = torch.Tensor


def _check_inputs(state: Tensor, step: Tensor, state_dim: int) -> tuple[Tensor, Tensor]:
    if state.shape[-1] != state_dim:
        raise ValueError(f"expected a state of width {state_dim}, got shape {tuple(state.shape)}.")
    flat = state.reshape(-1, state_dim)
    steps = step.reshape(-1).to(torch.int64)
    if steps.numel() != flat.shape[0]:
        raise ValueError(
            f"episode_step must hold one step per state: got {tuple(step.shape)} for states "
            f"{tuple(state.shape)}."
        )
    return flat, steps


class OpenLoopILQR(nn.Module):
    """Plans once per episode with iLQR and replays the plan open loop.

    Args:
        planner (ILQR): the solver; its ``horizon`` should be the episode length.
        max_iter (int, optional): iterations of the plan. Defaults to the planner's.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.ilqr import ILQR
        >>> from sdec_trl.baselines.mpc import OpenLoopILQR
        >>> system = make_system("pendubot")
        >>> policy = OpenLoopILQR(ILQR(system, horizon=20, max_iter=5))
        >>> state = system.sample_initial_state(3, torch.Generator().manual_seed(0))
        >>> a0 = policy(state, torch.zeros(3, 1, dtype=torch.int64))  # plans here
        >>> a1 = policy(state, torch.ones(3, 1, dtype=torch.int64))  # replays u_1
        >>> torch.equal(a1, policy.plan[:, 1].float()), a0.shape
        (True, torch.Size([3, 1]))
    """

    #: called as ``policy(state, episode_step)`` (see :meth:`ILQR.cold_start`)
    takes_step = True

    def __init__(self, planner: ILQR, *, max_iter: int | None = None) -> None:
        super().__init__()
        if not isinstance(planner, ILQR):
            raise ValueError(f"planner must be an ILQR, got {type(planner).__name__}.")
        self.planner = planner
        self.max_iter = max_iter
        self.plan: Tensor | None = None

    def forward(self, state: Tensor, episode_step: Tensor) -> Tensor:
        system = self.planner.system
        flat, steps = _check_inputs(state, episode_step, system.state_dim)
        n = flat.shape[0]
        restart = steps == 0
        if self.plan is None or self.plan.shape[0] != n or self.plan.device != flat.device:
            if not bool(restart.all()):
                raise ValueError(
                    "the open-loop iLQR policy plans at episode_step == 0: its first call (or a "
                    "call with a new batch size) must be at the start of every episode."
                )
            self.plan = None
        if bool(restart.any()):
            rows = restart.nonzero().flatten()
            sol = self.planner.solve(flat[rows], max_iter=self.max_iter)  # in the env's dtype
            if self.plan is None:
                self.plan = sol.actions
            else:
                self.plan[rows] = sol.actions
        t = steps.clamp(max=self.planner.horizon - 1)
        action = self.plan[torch.arange(n, device=flat.device), t]
        return action.to(state.dtype).reshape(*state.shape[:-1], system.action_dim)


class RecedingHorizonILQR(nn.Module):
    """Receding-horizon iLQR (MPC), batched over envs, with warm starts.

    Args:
        planner (ILQR): the solver over the MPC horizon (usually with the LQR terminal cost).
        replan_every (int, optional): re-plan every ``k`` steps (>= 1). Defaults to 1.
        iterations (int, optional): iLQR iterations of a warm-started re-plan. Defaults to 3.
        initial_iterations (int, optional): iterations of the cold plan at ``episode_step == 0``.
            Defaults to the planner's ``max_iter``.
        feedback (bool, optional): between re-plans, apply ``ubar_j + K_j (x ⊖ xbar_j)``
            rather than ``ubar_j``. Defaults to True.
        terminal_gain (Tensor, optional): an LQR gain ``[m, n]`` about the target: the warm start
            follows the LQR beyond the end of the shifted plan; without it the last action is
            held.
        restart_policy (callable, optional): ``state -> action``; when given, every re-plan also
            optimises the closed-loop rollout of this policy from the current state (a second
            start, batched with the warm start) and keeps the better plan. A warm start alone can
            stay trapped in the local minimum it came from after the noise pushed the state
            elsewhere (on the pendulum: circling instead of catching at the top).

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.ilqr import ILQR
        >>> from sdec_trl.baselines.mpc import RecedingHorizonILQR
        >>> system = make_system("pendubot")
        >>> mpc = RecedingHorizonILQR(ILQR(system, horizon=10, max_iter=5), iterations=1)
        >>> state = system.sample_initial_state(2, torch.Generator().manual_seed(0))
        >>> step = torch.zeros(2, 1, dtype=torch.int64)
        >>> for _ in range(3):
        ...     action = mpc(state, step)
        ...     state, step = system.dynamics(state, action), step + 1
        >>> mpc.plan_step.tolist()  # re-planned at every step
        [2, 2]
    """

    #: called as ``policy(state, episode_step)`` (see :meth:`ILQR.cold_start`)
    takes_step = True

    def __init__(
        self,
        planner: ILQR,
        *,
        replan_every: int = 1,
        iterations: int = 3,
        initial_iterations: int | None = None,
        feedback: bool = True,
        terminal_gain: Tensor | None = None,
        restart_policy: Callable[[Tensor], Tensor] | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(planner, ILQR):
            raise ValueError(f"planner must be an ILQR, got {type(planner).__name__}.")
        check_int("replan_every", replan_every)
        check_int("iterations", iterations)
        check_int("initial_iterations", initial_iterations, optional=True)
        if replan_every > planner.horizon:
            raise ValueError(
                f"replan_every ({replan_every}) must not exceed the MPC horizon "
                f"({planner.horizon}): the plan would run out between re-plans."
            )
        self.planner = planner
        self.replan_every = replan_every
        self.iterations = iterations
        self.initial_iterations = initial_iterations
        self.feedback = bool(feedback)
        self.terminal_gain = None if terminal_gain is None else terminal_gain.to(torch.float64)
        if restart_policy is not None and not callable(restart_policy):
            raise ValueError(
                f"restart_policy must be callable or None, got {type(restart_policy).__name__}."
            )
        self.restart_policy = restart_policy
        self.actions: Tensor | None = None
        self.states: Tensor | None = None
        self.gains: Tensor | None = None
        self.plan_step: Tensor | None = None

    def _shifted(self, rows: Tensor, shift: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The plans of ``rows`` shifted by ``shift`` steps: ``(ubar, xbar, K)``, each of
        horizon ``T``. Past the old plan's end the tail is the LQR about the target
        (``ubar = u*``, ``xbar = x*``, ``K = -K_lqr``) or, without a terminal gain, the last
        action held with no feedback."""
        planner = self.planner
        system, T = planner.system, planner.horizon
        ubar, xbar, gains = self.actions[rows], self.states[rows, :-1], self.gains[rows]
        b, m, n = ubar.shape[0], ubar.shape[-1], xbar.shape[-1]
        if self.terminal_gain is None:
            u_tail = ubar[:, -1:].expand(-1, T, -1)
            x_tail = xbar[:, -1:].expand(-1, T, -1)
            k_tail = torch.zeros_like(gains)
        else:
            u_tail = system.target_action.to(ubar).expand(b, T, m)
            x_tail = system.target_state.to(ubar).expand(b, T, n)
            k_tail = (-self.terminal_gain.to(ubar)).expand(b, T, m, n)
        index = (torch.arange(T, device=rows.device)[None] + shift[:, None]).clamp(max=2 * T - 1)

        def take(head: Tensor, tail: Tensor) -> Tensor:
            both = torch.cat([head, tail], 1)
            idx = index.reshape(b, T, *([1] * (both.dim() - 2))).expand(b, T, *both.shape[2:])
            return torch.gather(both, 1, idx)

        return take(ubar, u_tail), take(xbar, x_tail), take(gains, k_tail)

    def _warm_start(self, rows: Tensor, shift: Tensor, x0: Tensor) -> Tensor:
        """The warm start of a re-plan from ``x0``: the closed loop of the shifted plan,
        ``u_t = clip(ubar_t + K_t (x_t ⊖ xbar_t))`` (its locally optimal feedback), rolled out
        on the model. Replaying the shifted actions open loop instead would let an unstable
        system drift far from the old plan within the horizon."""
        system = self.planner.system
        ubar, xbar, gains = self._shifted(rows, shift)
        low, high = system.action_low.to(ubar), system.action_high.to(ubar)
        x, actions = x0, []
        with torch.no_grad():
            for t in range(ubar.shape[1]):
                e = system.state_error(x, xbar[:, t])
                u = torch.clamp(ubar[:, t] + (gains[:, t] @ e[..., None])[..., 0], low, high)
                actions.append(u)
                x = system.dynamics(x, u)
        return torch.stack(actions, 1)

    def _store(self, rows: Tensor, sol, steps: Tensor) -> None:
        self.actions[rows] = sol.actions
        self.states[rows] = sol.states
        self.gains[rows] = sol.gains
        self.plan_step[rows] = steps

    def forward(self, state: Tensor, episode_step: Tensor) -> Tensor:
        planner = self.planner
        system = planner.system
        flat, steps = _check_inputs(state, episode_step, system.state_dim)
        n, T, dev = flat.shape[0], planner.horizon, flat.device
        x = flat.to(torch.float64)
        restart = steps == 0
        if self.actions is None or self.actions.shape[0] != n or self.actions.device != dev:
            if not bool(restart.all()):
                raise ValueError(
                    "the iLQR-MPC policy starts planning at episode_step == 0: its first call (or "
                    "a call with a new batch size) must be at the start of every episode."
                )
            m, d = system.action_dim, system.state_dim
            self.actions = x.new_zeros(n, T, m)
            self.states = x.new_zeros(n, T + 1, d)
            self.gains = x.new_zeros(n, T, m, d)
            self.plan_step = torch.zeros(n, dtype=torch.int64, device=dev)
        offset = steps - self.plan_step
        warm = ~restart & ((offset >= self.replan_every) | (offset < 0))
        if bool(restart.any()):
            rows = restart.nonzero().flatten()
            sol = planner.solve(x[rows], max_iter=self.initial_iterations)
            self._store(rows, sol, steps[rows])
        if bool(warm.any()):
            rows = warm.nonzero().flatten()
            guess = self._warm_start(rows, offset[rows].clamp(min=0), x[rows])
            if self.restart_policy is None:
                sol = planner.solve(x[rows], guess, max_iter=self.iterations)
            else:
                with torch.no_grad():
                    other = planner.cold_start(x[rows], self.restart_policy)
                guesses = torch.stack([guess, other], 1)
                sol = planner.solve_best_of(x[rows], guesses, max_iter=self.iterations)
            self._store(rows, sol, steps[rows])
        j = (steps - self.plan_step).clamp(0, T - 1)
        idx = torch.arange(n, device=dev)
        action = self.actions[idx, j]
        if self.feedback:
            error = system.state_error(x, self.states[idx, j])
            action = action + (self.gains[idx, j] @ error[..., None])[..., 0]
            low, high = system.action_low.to(action), system.action_high.to(action)
            action = torch.clamp(action, low, high)
        return action.to(state.dtype).reshape(*state.shape[:-1], system.action_dim)
