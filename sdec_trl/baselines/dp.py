r"""Dynamic programming on a grid: the exact reference controller of two-dimensional systems.

For a system with a 2-D state (the pendulum), the optimal finite-horizon policy of the
evaluation protocol's objective (the undiscounted return over the episode) is computed by
backward induction on a grid of states,

.. math::

    V_T \equiv 0, \qquad
    V_t(x) = \max_{a \in \mathcal A} \Big[ r(x, a) + \gamma\,
        \mathbb E_\varepsilon\, V_{t+1}\big(f(x, a) + \varepsilon\big) \Big],

with ``A`` a grid of actions over the box, the expectation by Gauss-Hermite quadrature over the
Gaussian noise of each perturbed coordinate, and ``V_{t+1}`` between grid points by bilinear
interpolation (periodic along angle coordinates, clamped at the box along the others). The
controller then acts greedily on the real state (not the nearest grid point): at step ``t`` it
evaluates the bracket for every action from the exact state and takes the best. The interpolation
weights of every (grid point, action, noise node) are computed once; each backup is one gather.

With ``discount < 1`` and ``stationary=True`` the same backup is iterated to the fixed point of
the discounted problem instead (value iteration), and the policy does not depend on time.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from sdec_trl.checks import check_int, check_real
from sdec_trl.systems import ControlSystem

__all__ = ["GridDynamicProgramming"]

Tensor = torch.Tensor


class GridDynamicProgramming(nn.Module):
    """Optimal control of a 2-D-state system by dynamic programming on a grid.

    ``forward(state, episode_step) -> action``: the greedy action of ``V_{t+1}`` at the exact
    state (``episode_step = t``; the stationary policy ignores it).

    Args:
        system (ControlSystem): a system with ``state_dim == 2`` and ``action_dim == 1``.
        state_low (sequence of float, optional): lower corner of the grid, one number per state
            coordinate; angle coordinates default to ``-pi`` (and are periodic, their upper
            corner ``pi``); the others must be given.
        state_high (sequence of float, optional): the upper corner.
        grid (sequence of int, optional): points per coordinate. Defaults to ``(241, 241)``.
        actions (int, optional): points of the action grid over the box. Defaults to 41.
        quadrature (int, optional): Gauss-Hermite nodes per noisy coordinate. Defaults to 7.
        horizon (int, optional): steps of the finite-horizon problem. Defaults to the system's.
        discount (float, optional): ``gamma`` of the backup. Defaults to 1 (the protocol's
            undiscounted return).
        stationary (bool, optional): solve the discounted infinite-horizon problem by value
            iteration (needs ``discount < 1``) instead of backward induction. Defaults to False.
        tol (float, optional): value-iteration stop (sup-norm change). Defaults to 1e-6.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.dp import GridDynamicProgramming
        >>> system = make_system("pendulum")
        >>> dp = GridDynamicProgramming(system, state_low=[-3.1416, -8.0], state_high=[3.1416, 8.0],
        ...                             grid=(31, 31), actions=5, horizon=10)
        >>> dp.values.shape  # V_0 .. V_10 on the grid
        torch.Size([11, 31, 31])
        >>> a = dp(torch.tensor([[0.1, 0.0]]), torch.zeros(1, 1, dtype=torch.int64))
        >>> a.shape, float(a) < 0  # pushes back towards upright
        (torch.Size([1, 1]), True)
    """

    #: called as ``policy(state, episode_step)``
    takes_step = True

    @staticmethod
    def solves(system: ControlSystem) -> bool:
        """Whether the grid solves ``system``: a 2-D state and a 1-D action."""
        return system.state_dim == 2 and system.action_dim == 1

    def __init__(
        self,
        system: ControlSystem,
        *,
        state_low: Sequence[float] | None = None,
        state_high: Sequence[float] | None = None,
        grid: Sequence[int] = (241, 241),
        actions: int = 41,
        quadrature: int = 7,
        horizon: int | None = None,
        discount: float = 1.0,
        stationary: bool = False,
        tol: float = 1e-6,
    ) -> None:
        super().__init__()
        if not isinstance(system, ControlSystem):
            raise ValueError(f"system must be a ControlSystem, got {type(system).__name__}.")
        if not self.solves(system):
            raise ValueError(
                "the grid dynamic programming solves systems with a 2-D state and a 1-D action; "
                f"{system.name!r} has state_dim={system.state_dim}, "
                f"action_dim={system.action_dim}."
            )
        self.system = system
        grid = tuple(check_int(f"grid[{i}]", n, 2) for i, n in enumerate(grid))
        if len(grid) != 2:
            raise ValueError(f"grid must give 2 sizes, got {grid!r}.")
        self.num_actions = check_int("actions", actions, 2)
        self.quadrature = check_int("quadrature", quadrature)
        self.horizon = system.horizon if horizon is None else check_int("horizon", horizon)
        self.discount = check_real("discount", discount, low=0.0, high=1.0, low_open=True)
        self.stationary = bool(stationary)
        if self.stationary and self.discount >= 1.0:
            raise ValueError("stationary=True solves the discounted problem: give discount < 1.")
        angles = set(system.angle_coordinates or ())
        self.periodic = [i in angles for i in range(2)]
        low, high = [], []
        for i in range(2):
            lo = None if state_low is None else state_low[i]
            hi = None if state_high is None else state_high[i]
            if self.periodic[i]:
                lo, hi = (-np.pi if lo is None else lo), (np.pi if hi is None else hi)
            if lo is None or hi is None:
                raise ValueError(
                    f"state coordinate {i} of {system.name!r} is not an angle: give its grid "
                    "range with state_low= and state_high=."
                )
            lo, hi = check_real(f"state_low[{i}]", lo), check_real(f"state_high[{i}]", hi)
            if not lo < hi:
                raise ValueError(f"state_low[{i}] must be below state_high[{i}], got {lo}, {hi}.")
            low.append(lo)
            high.append(hi)
        self.low = torch.tensor(low, dtype=torch.float64)
        self.high = torch.tensor(high, dtype=torch.float64)
        self.grid = grid
        # grid points: periodic coordinates leave out the right end (it is the left one)
        axes = []
        for i, n in enumerate(grid):
            if self.periodic[i]:
                axes.append(low[i] + (high[i] - low[i]) * torch.arange(n, dtype=torch.float64) / n)
            else:
                axes.append(torch.linspace(low[i], high[i], n, dtype=torch.float64))
        self.axes = axes
        mesh = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
        self.register_buffer(
            "action_grid",
            torch.linspace(
                float(system.action_low[0]),
                float(system.action_high[0]),
                self.num_actions,
                dtype=torch.float64,
            )[:, None],
        )
        nodes, weights = np.polynomial.hermite_e.hermegauss(self.quadrature)
        self._nodes = torch.tensor(nodes, dtype=torch.float64)
        self._node_weights = torch.tensor(weights / weights.sum(), dtype=torch.float64)
        reward, index, weight = self._bracket_parts(mesh)
        values = [torch.zeros(grid, dtype=torch.float64)]
        if self.stationary:
            V = values[0].reshape(-1)
            for _ in range(100_000):
                new = (reward + self.discount * (V[index] * weight).sum(-1)).amax(-1)
                done = float((new - V).abs().max()) <= tol
                V = new
                if done:
                    break
            values = [V.reshape(grid)] * 2
        else:
            V = values[0].reshape(-1)
            for _ in range(self.horizon):
                V = (reward + self.discount * (V[index] * weight).sum(-1)).amax(-1)
                values.append(V.reshape(grid))
            values = values[::-1]  # V_0 .. V_T
        self.register_buffer("values", torch.stack(values))

    # ------------------------------------------------------------------ the backup's parts
    def _noise_nodes(self) -> tuple[Tensor, Tensor]:
        """The quadrature's displacements ``[K, 2]`` and weights ``[K]`` over the noise."""
        std = self.system.noise_std.double()
        noisy = [i for i in range(2) if float(std[i]) > 0]
        if not noisy:
            return torch.zeros(1, 2, dtype=torch.float64), torch.ones(1, dtype=torch.float64)
        per = [self._nodes * float(std[i]) for i in noisy]
        w = [self._node_weights for _ in noisy]
        disp = torch.stack(torch.meshgrid(*per, indexing="ij"), -1).reshape(-1, len(noisy))
        wts = torch.stack(torch.meshgrid(*w, indexing="ij"), -1).reshape(-1, len(noisy)).prod(-1)
        full = torch.zeros(disp.shape[0], 2, dtype=torch.float64)
        full[:, noisy] = disp
        return full, wts

    def _interpolation(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Flat grid indices ``[*, 4]`` and bilinear weights ``[*, 4]`` of states ``[*, 2]``."""
        idx, frac = [], []
        for i, n in enumerate(self.grid):
            lo, hi = float(self.low[i]), float(self.high[i])
            if self.periodic[i]:
                u = (x[..., i] - lo) / (hi - lo) * n
                base = torch.floor(u)
                f = u - base
                i0 = torch.remainder(base.long(), n)
                i1 = torch.remainder(i0 + 1, n)
            else:
                u = ((x[..., i] - lo) / (hi - lo) * (n - 1)).clamp(0, n - 1)
                base = torch.floor(u).clamp(max=n - 2)
                f = u - base
                i0 = base.long()
                i1 = i0 + 1
            idx.append((i0, i1))
            frac.append(f)
        (a0, a1), (b0, b1) = idx
        fa, fb = frac
        n1 = self.grid[1]
        index = torch.stack([a0 * n1 + b0, a0 * n1 + b1, a1 * n1 + b0, a1 * n1 + b1], -1)
        weight = torch.stack([(1 - fa) * (1 - fb), (1 - fa) * fb, fa * (1 - fb), fa * fb], -1)
        return index, weight

    @torch.no_grad()
    def _bracket_parts(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """For states ``[N, 2]``: the rewards ``[N, A]`` and the interpolation of every noisy
        next state, indices and weights ``[N, A, 4 K]`` (the quadrature weights folded in)."""
        system = self.system
        n, A = x.shape[0], self.num_actions
        xs = x[:, None, :].expand(n, A, 2).reshape(-1, 2)
        acts = self.action_grid[None].expand(n, A, 1).reshape(-1, 1)
        dtype = system.noise_std.dtype
        nxt = system.dynamics(xs.to(dtype), acts.to(dtype)).double()
        reward = system.reward(xs.to(dtype), acts.to(dtype)).double().reshape(n, A)
        disp, wts = self._noise_nodes()
        k = disp.shape[0]
        index, weight = self._interpolation(nxt[:, None, :] + disp)  # [n A, K, 4]
        weight = weight * wts[:, None]
        return reward, index.reshape(n, A, 4 * k), weight.reshape(n, A, 4 * k)

    # ------------------------------------------------------------------ the policy
    @torch.no_grad()
    def forward(self, state: Tensor, episode_step: Tensor) -> Tensor:
        if state.shape[-1] != 2:
            raise ValueError(f"expected states of width 2, got shape {tuple(state.shape)}.")
        flat = state.reshape(-1, 2).double()
        steps = episode_step.reshape(-1).long()
        if steps.numel() != flat.shape[0]:
            raise ValueError(
                f"episode_step must hold one step per state: got {tuple(episode_step.shape)} "
                f"for states {tuple(state.shape)}."
            )
        t_next = torch.ones_like(steps) if self.stationary else (steps + 1).clamp(max=self.horizon)
        reward, index, weight = self._bracket_parts(flat)
        V = self.values.reshape(self.values.shape[0], -1)[t_next]  # [N, cells]
        future = (
            torch.gather(V, 1, index.reshape(flat.shape[0], -1)).reshape(index.shape) * weight
        ).sum(-1)
        best = (reward + self.discount * future).argmax(-1)
        action = self.action_grid[best]
        return action.to(state.dtype).reshape(*state.shape[:-1], 1)
