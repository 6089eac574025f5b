"""Sampling-based MPC on the true model: the cross-entropy method over action sequences.

A reference controller rather than a competitor: with a large sampling budget and a long
horizon it approaches the best return the known noise-free dynamics allow from a state, so it
tells whether a learned controller's return is far from what the system permits (the paper's
targets came from the authors' own simulators, which differ from this library's). It needs no
derivative, no quadratic expansion and no target equilibrium, so it applies to any
:class:`~sdec_trl.ControlSystem`, the cart-pole's track limit and termination included.

At every control step, for each env of the batch (all envs at once, one tensor batch of
``num_envs * samples`` rollouts):

1. sample ``samples`` action sequences of length ``H = min(horizon, steps left in the episode)``
   around the current mean ``mu`` with standard deviation ``std`` (temporally correlated
   Gaussian noise, clipped to the action box), plus ``mu`` itself and the previous best plan;
2. roll each out on the noise-free model ``x_{t+1} = f(x_t, u_t)`` and score it by the
   undiscounted return of the evaluation protocol: ``sum_t r(x_t, u_t)``, the system's
   ``termination_reward`` on a failed step and nothing after it;
3. refit ``mu`` and ``std`` to the ``elites`` best sequences (smoothed by ``momentum``) and repeat
   ``iterations`` times; apply the first action of the best sequence found, and keep the rest,
   shifted by one step, as the next step's warm start (certainty-equivalent receding horizon).
"""

from __future__ import annotations

import torch
from torch import nn

from sdec_trl.checks import check_int, check_positive, check_real
from sdec_trl.systems import ControlSystem

__all__ = ["CrossEntropyMPC"]

Tensor = torch.Tensor


class CrossEntropyMPC(nn.Module):
    """Receding-horizon cross-entropy-method MPC over the noise-free dynamics, batched over envs.

    Args:
        system (ControlSystem): the system; its ``f``, ``r``, failure termination and horizon.
        horizon (int, optional): planning horizon ``H`` (shortened to the steps left in the
            episode). Defaults to 50.
        samples (int, optional): sampled sequences per env and iteration. Defaults to 256.
        iterations (int, optional): CEM iterations per control step. Defaults to 4.
        elites (int, optional): sequences the distribution is refitted to. Defaults to 32.
        init_std (float, optional): initial standard deviation as a fraction of the action
            range ``high - low``. Defaults to 0.5.
        min_std (float, optional): floor of the standard deviation (same units). Defaults to 0.02.
        momentum (float, optional): weight of the previous ``(mu, std)`` in a refit, in
            ``[0, 1)``. Defaults to 0.1.
        noise_correlation (float, optional): ``beta`` of the sampling noise
            ``e_t = beta e_{t-1} + sqrt(1 - beta^2) n_t`` (smooth sequences explore swings
            better than white noise), in ``[0, 1)``. Defaults to 0.5.
        seed (int, optional): seed of the sampling generator. Defaults to 0.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.sampling_mpc import CrossEntropyMPC
        >>> system = make_system("pendulum")
        >>> mpc = CrossEntropyMPC(system, horizon=10, samples=16, iterations=2, elites=4)
        >>> state = torch.tensor([[3.0, 0.0], [0.1, 0.0]])
        >>> action = mpc(state, torch.zeros(2, 1, dtype=torch.int64))
        >>> action.shape, bool((action.abs() <= 2).all())
        (torch.Size([2, 1]), True)
    """

    #: called as ``policy(state, episode_step)``
    takes_step = True

    def __init__(
        self,
        system: ControlSystem,
        *,
        horizon: int = 50,
        samples: int = 256,
        iterations: int = 4,
        elites: int = 32,
        init_std: float = 0.5,
        min_std: float = 0.02,
        momentum: float = 0.1,
        noise_correlation: float = 0.5,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not isinstance(system, ControlSystem):
            raise ValueError(f"system must be a ControlSystem, got {type(system).__name__}.")
        self.system = system
        self.horizon = check_int("horizon", horizon)
        self.samples = check_int("samples", samples)
        self.iterations = check_int("iterations", iterations)
        self.elites = check_int("elites", elites)
        if self.elites > self.samples:
            raise ValueError(f"elites ({elites}) must not exceed samples ({samples}).")
        self.init_std = check_positive("init_std", init_std)
        self.min_std = check_positive("min_std", min_std)
        self.momentum = check_real("momentum", momentum, low=0.0, high=1.0, high_open=True)
        self.noise_correlation = check_real(
            "noise_correlation", noise_correlation, low=0.0, high=1.0, high_open=True
        )
        self.seed = int(seed)
        self.generator: torch.Generator | None = None
        self.plan: Tensor | None = None  # [N, horizon, action_dim], the warm starts

    def _bounds(self, like: Tensor) -> tuple[Tensor, Tensor]:
        low = self.system.action_low.to(device=like.device, dtype=like.dtype)
        high = self.system.action_high.to(device=like.device, dtype=like.dtype)
        return low, high

    def returns(self, state: Tensor, actions: Tensor) -> Tensor:
        """Undiscounted returns of action sequences ``[B, H, m]`` from states ``[B, n]`` on the
        noise-free model, with the env's failure semantics: ``[B]``."""
        system = self.system
        total = state.new_zeros(state.shape[0])
        alive = torch.ones(state.shape[0], dtype=torch.bool, device=state.device)
        x = state
        for t in range(actions.shape[1]):
            u = actions[:, t]
            r = system.reward(x, u)
            x = system.dynamics(x, u)
            if system.has_termination:
                r, failed = system.failure_step(r, x)
                total = total + torch.where(alive, r, torch.zeros_like(r))
                alive = alive & ~failed
            else:
                total = total + r
        return total

    def forward(self, state: Tensor, episode_step: Tensor) -> Tensor:
        system = self.system
        n, m = system.state_dim, system.action_dim
        flat = state.reshape(-1, n)
        steps = episode_step.reshape(-1).to(torch.int64)
        b = flat.shape[0]
        low, high = self._bounds(flat)
        span = high - low
        if self.generator is None or self.generator.device != flat.device:
            self.generator = torch.Generator(device=flat.device).manual_seed(self.seed)
        if self.plan is None or self.plan.shape[0] != b or self.plan.device != flat.device:
            self.plan = ((low + high) / 2).expand(b, self.horizon, m).clone()
        restart = steps == 0
        if bool(restart.any()):
            self.plan[restart] = (low + high) / 2
        left = int((system.horizon - steps).clamp(min=1).max())
        h = min(self.horizon, left)
        mu = self.plan[:, :h].to(flat.dtype)
        std = (self.init_std * span).expand(b, h, m).clone()
        best, best_return = mu.clone(), self.returns(flat, mu)
        k = self.samples
        beta = self.noise_correlation
        start = flat.repeat_interleave(k, 0)
        for _ in range(self.iterations):
            white = torch.randn(b, k, h, m, generator=self.generator, device=flat.device)
            noise = torch.empty_like(white)
            noise[:, :, 0] = white[:, :, 0]
            for t in range(1, h):
                noise[:, :, t] = beta * noise[:, :, t - 1] + (1 - beta**2) ** 0.5 * white[:, :, t]
            seqs = (mu.unsqueeze(1) + std.unsqueeze(1) * noise.to(flat.dtype)).clamp(low, high)
            seqs[:, 0] = mu  # the current mean is always a candidate
            seqs[:, 1] = best
            ret = self.returns(start, seqs.reshape(b * k, h, m)).reshape(b, k)
            top, idx = ret.topk(self.elites, dim=1)
            elite = seqs.gather(1, idx[..., None, None].expand(-1, -1, h, m))
            better = top[:, 0] > best_return
            best = torch.where(better[:, None, None], elite[:, 0], best)
            best_return = torch.where(better, top[:, 0], best_return)
            c = self.momentum
            mu = c * mu + (1 - c) * elite.mean(1)
            std = (c * std + (1 - c) * elite.std(1, unbiased=False)).clamp_min(
                self.min_std * float(span.min())
            )
        # warm start of the next step: the best plan shifted by one, its last action held
        shifted = torch.cat([best[:, 1:], best[:, -1:]], 1)
        self.plan[:, :h] = shifted.to(self.plan.dtype)
        if h < self.horizon:
            self.plan[:, h:] = best[:, -1:].to(self.plan.dtype)
        action = best[:, 0]
        return action.to(state.dtype).reshape(*state.shape[:-1], m)
