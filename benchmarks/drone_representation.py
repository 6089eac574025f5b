"""Can the spectral critic's features hold a good drone controller? (issue #11, RESULTS finding 17)

The drone's learned spectral critics prefer full differential thrust near the hover, where the
true values fall (finding 16). This script separates the representation from the fitting loop,
as ``benchmarks/lq_representation.py`` does on the LQ problem: it fits the critic's head by exact
ridge least squares to a known, good ``Q`` and evaluates the greedy policy of the fitted ``Q``.

The known ``Q`` is that of the LQR feedback about the hover on the training problem (sigma 0,
termination priced at ``--failure-reward``, ``gamma = 0.99``):
``Q(s, a) = r(s, a) + gamma V_LQR(f(s, a))`` with ``V_LQR`` a batched rollout of the LQR law from
``f(s, a)`` (``--horizon`` steps; a failure pays the price and ends it). One step of policy
improvement on it is at least as good as LQR where the fit is exact, so the greedy policy of the
fitted ``Q`` (the best action on a ``--grid`` x ``--grid`` action grid) should score near LQR if
the features can hold it.

The fit uses the critic's own features, ``psi(f(s, a))`` as the training pipeline builds them
(``make_features`` from a config), with the LayerNorm of the spectral critic (``normalize``)
or without it (the raw features ``sqrt(m) psi``). States: 50-step LQR trajectories from starts
uniform in ``target +- --box`` (px, px_dot, pz, pz_dot, theta, theta_dot), actions the LQR's
plus Gaussian noise (``--action-noise``), clipped to the action box. ``--mlp-steps N`` also fits
the MLP critic's form ``Q = net([obs(s), a])`` by N Adam steps on the same data (is it the
features, or any fitted Q?). ``--repeat k`` makes the decision every k steps (the action held
k steps: the critic sees ``f^k``, the discounted sum of the k rewards and ``gamma^k``), so one
decision moves the state k times as far.

    python benchmarks/drone_representation.py [--features rff nystrom] [--num-features 512 4096]
        [--bandwidths 1.0 0.5] [--box 0.1 0.1 0.1 0.1 0.1 0.3] [--repeat 10] [--mlp-steps 5000]

Prints how much the action matters at the hover (the known ``Q`` over the action grid), then per
setting the fit's RMS (beside the target's spread), the greedy action at the hover (LQR's: the
hover thrust, 0.8 on both rotors) and the greedy policy's mean return on the starts of
``--eval-seed`` (the evaluation system, undiscounted) beside LQR's and the open-loop hover
thrust's.
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch
from tensordict.nn import TensorDictModule

from sdec_trl import make_system
from sdec_trl.baselines.controllers import DEFAULT_OPTIONS, make_controller
from sdec_trl.evaluation import evaluate_policy
from sdec_trl.systems.quadrotor2d import make_quadrotor2d
from sdec_trl.training.components import make_features
from sdec_trl.training.config import SACConfig

F64 = torch.float64


def lqr_value(system, lqr, x, horizon):
    """Discounted return of the LQR law from states ``x`` on the (priced) training problem."""
    value = torch.zeros(x.shape[0], dtype=F64)
    alive = torch.ones(x.shape[0], dtype=torch.bool)
    discount = 1.0
    for _ in range(horizon):
        a = lqr(x)
        x_next = system.dynamics(x, a)
        r, failed = system.failure_step(system.reward(x, a).to(F64), x_next)
        value += discount * r * alive
        alive = alive & ~failed
        x = x_next
        discount *= system.gamma
        if not bool(alive.any()):
            break
    return value


def sample_data(system, lqr, n, box, action_noise, generator):
    """States along 50-step LQR trajectories from starts uniform in ``target +- box``, and LQR
    actions plus Gaussian noise, clipped to the action box."""
    centre = system.target_state.to(F64)
    half = torch.tensor(box, dtype=F64)
    starts = centre + half * (2 * torch.rand(n // 50, 6, generator=generator, dtype=F64) - 1)
    states, x = [], starts
    for _ in range(50):
        states.append(x)
        x = system.dynamics(x, lqr(x))
        x = torch.where(system.is_failure(x)[:, None], starts, x)
    s = torch.cat(states)
    noise = torch.randn(s.shape[0], 2, generator=generator, dtype=F64)
    return s, (lqr(s) + action_noise * noise).clamp(-1.0, 1.0)


def repeated(system, k):
    """The drone deciding every ``k`` steps: the action held for ``k`` noise-free steps, the
    rewards summed with the discount, ``gamma^k`` per decision (the failure checked at the end)."""
    if k == 1:
        return system

    def dynamics(x, a):
        for _ in range(k):
            x = system.dynamics(x, a)
        return x

    def reward(x, a):
        total, discount = 0.0, 1.0
        for _ in range(k):
            total = total + discount * system.reward(x, a)
            x, discount = system.dynamics(x, a), discount * system.gamma
        return total

    return make_quadrotor2d_like(system, dynamics, reward, k)


def make_quadrotor2d_like(system, dynamics, reward, k):
    from sdec_trl.systems.base import ControlSystem

    return ControlSystem(
        name=f"{system.name}_x{k}",
        description=f"{system.description}, every {k} steps",
        state_dim=system.state_dim,
        action_dim=system.action_dim,
        dynamics=dynamics,
        reward=reward,
        reward_max=system.reward_max,
        observe=system.observe,
        sample_initial_state=system._sample_initial_state,
        action_low=system.action_low.tolist(),
        action_high=system.action_high.tolist(),
        noise_std=system.noise_std.tolist(),
        horizon=system.horizon // k,
        dt=system.dt * k,
        gamma=system.gamma**k,
        termination=system._termination,
        termination_reward=system.termination_reward,
        observation_low=system.observation_low.tolist(),
        observation_high=system.observation_high.tolist(),
        target_state=system.target_state.tolist(),
        target_action=system.target_action.tolist(),
        angle_coordinates=list(system.angle_coordinates),
    )


class Hold(torch.nn.Module):
    """Calls ``policy`` every ``k``-th step of the (lock-step) evaluation and holds its action."""

    def __init__(self, policy, k):
        super().__init__()
        self.policy, self.k, self.t, self.action = policy, k, 0, None

    def forward(self, state):
        if self.t % self.k == 0:
            self.action = self.policy(state)
        self.t += 1
        return self.action


def spectral_q(system, features, w, normalize):
    """The critic's ``Q = r(s, a) + gamma [psi(f(s, a)), 1] w``."""
    return lambda s, a: (
        system.reward(s, a).to(F64) + system.gamma * (design(features, s, a, normalize) @ w)
    )


def fit_mlp(system, s, a, q, steps, seed):
    """The MLP critic's form, ``Q = net([obs(s), a])`` (2 x 256, ReLU), fitted by Adam to ``q``;
    returns ``(q function, rms)``."""
    torch.manual_seed(seed)
    x = torch.cat([system.observe(s), a], -1).float()
    mean, std = x.mean(0), x.std(0) + 1e-6
    y_mean, y_std = q.mean().float(), q.std().float()
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 1),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    y = ((q.float() - y_mean) / y_std)[:, None]
    for _ in range(steps):
        i = torch.randint(len(x), (1024,))
        loss = (net((x[i] - mean) / std) - y[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()

    def q_fn(s_, a_):
        with torch.no_grad():
            z = (torch.cat([system.observe(s_), a_], -1).float() - mean) / std
            return (net(z)[:, 0] * y_std + y_mean).to(F64)

    return q_fn, float((q_fn(s, a) - q).pow(2).mean().sqrt())


def design(features, s, a, normalize):
    """``[psi(f(s, a)), 1]`` in float64: with the critic's LayerNorm, or raw (``sqrt(m) psi``)."""
    psi, _ = features.embed(s.float(), a.float())
    if normalize:
        psi = torch.nn.functional.layer_norm(psi, (psi.shape[-1],))
    else:
        psi = psi * psi.shape[-1] ** 0.5
    return torch.cat([psi.to(F64), torch.ones(psi.shape[0], 1, dtype=F64)], 1)


def fit_head(features, s, a, target, ridge, normalize, chunk=8192):
    """Ridge least squares of ``target`` on ``[psi, 1]`` (the bias unpenalised): ``(w, rms)``."""
    m = features.num_features
    gram = torch.zeros(m + 1, m + 1, dtype=F64)
    rhs = torch.zeros(m + 1, dtype=F64)
    for i in range(0, len(s), chunk):
        X = design(features, s[i : i + chunk], a[i : i + chunk], normalize)
        gram += X.T @ X
        rhs += X.T @ target[i : i + chunk]
    n = len(s)
    penalty = ridge * torch.eye(m + 1, dtype=F64)
    penalty[-1, -1] = 0.0
    w = torch.linalg.solve(gram / n + penalty, rhs / n)
    sq = sum(
        float(
            (
                design(features, s[i : i + chunk], a[i : i + chunk], normalize) @ w
                - target[i : i + chunk]
            )
            .pow(2)
            .sum()
        )
        for i in range(0, len(s), chunk)
    )
    return w, (sq / n) ** 0.5


class GreedyPolicy(torch.nn.Module):
    """``argmax_a q(s, a)`` over a ``grid`` x ``grid`` action grid."""

    def __init__(self, q, grid):
        super().__init__()
        self.q_fn = q
        u = torch.linspace(-1.0, 1.0, grid)
        self.actions = torch.cartesian_prod(u, u)  # [G, 2]

    def q(self, state):
        b, g = state.shape[0], self.actions.shape[0]
        s = state.to(F64).repeat_interleave(g, 0)
        a = self.actions.to(F64).repeat(b, 1)
        return self.q_fn(s, a).reshape(b, g)

    def forward(self, state):
        return self.actions[self.q(state).argmax(-1)].to(state.dtype)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", nargs="+", default=["rff"], choices=["rff", "nystrom"])
    parser.add_argument("--num-features", nargs="+", type=int, default=[512, 4096])
    parser.add_argument("--bandwidths", nargs="+", type=float, default=[1.0, 0.5, 0.25])
    parser.add_argument("--bandwidth-scales", nargs="+", type=float, default=None)
    parser.add_argument("--normalize", nargs="+", type=int, default=[1, 0])
    parser.add_argument("--ridge", type=float, default=1e-6)
    parser.add_argument("--samples", type=int, default=40_000)
    parser.add_argument("--box", nargs=6, type=float, default=[0.3, 0.3, 0.3, 0.3, 0.3, 1.0])
    parser.add_argument("--action-noise", type=float, default=0.3)
    parser.add_argument("--failure-reward", type=float, default=-100.0)
    parser.add_argument("--horizon", type=int, default=400)
    parser.add_argument("--grid", type=int, default=21)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-seed", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=1, help="decide every k steps")
    parser.add_argument(
        "--shaping", type=float, default=0.0, help="train on the reward plus c x LQR's extra costs"
    )
    parser.add_argument("--mlp-steps", type=int, default=0, help="also fit the MLP critic's form")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(args.seed)
    train = make_quadrotor2d(
        0.0, terminate=True, failure_reward=args.failure_reward, training_cost=args.shaping
    )
    weights = DEFAULT_OPTIONS["quadrotor2d"]["lqr"]
    scale = max(args.shaping, 1.0)  # the LQR of the shaped cost (c <= 1: the library's)
    lqr = make_controller(
        "lqr",
        make_system("quadrotor2d"),
        state_cost=[scale * w for w in weights["state_cost"]],
        action_cost=scale * weights["action_cost"],
    ).module.to(F64)
    s, a = sample_data(train, lqr, args.samples, args.box, args.action_noise, gen)
    decide = repeated(train, args.repeat)  # the system the critic sees: f^k, r_k, gamma^k
    fsa = decide.dynamics(s, a)
    v_next = lqr_value(train, lqr, fsa, args.horizon)
    r = decide.reward(s, a).to(F64)
    r_step, failed = decide.failure_step(r, fsa)
    q = r_step + decide.gamma * v_next * ~failed
    target = (q - r) / decide.gamma  # what w . psi(f(s, a)) must hold
    print(
        f"{len(s)} samples, {int(failed.sum())} failing; target mean {target.mean():.3f}, "
        f"std {target.std():.3f}, range [{target.min():.2f}, {target.max():.2f}]"
    )
    evaluation = make_system("quadrotor2d")
    kw = {"num_episodes": args.episodes, "seed": args.eval_seed}
    lqr_td = TensorDictModule(lqr, in_keys=["state"], out_keys=["action"])
    hover = torch.tensor([train.target_action.tolist()], dtype=F64)
    base = evaluate_policy(lqr_td, evaluation, **kw).mean
    hold = TensorDictModule(
        lambda x: hover.expand(x.shape[0], 2).to(x.dtype), in_keys=["state"], out_keys=["action"]
    )
    print(
        f"LQR {base:.3f}; hover thrust open loop {evaluate_policy(hold, evaluation, **kw).mean:.3f}"
    )
    x_goal = train.target_state.to(F64)[None]
    print(f"LQR action at the hover {lqr(x_goal)[0].tolist()}")
    # how much the action matters at the hover: the known Q over the greedy policy's grid
    grid = GreedyPolicy(None, args.grid).actions.to(F64)
    x = x_goal.expand(len(grid), 6)
    q_goal = decide.reward(x, grid).to(F64) + decide.gamma * lqr_value(
        train, lqr, decide.dynamics(x, grid), args.horizon
    )
    print(
        f"Q_LQR(hover, a) over the {len(grid)}-action grid: from {q_goal.min():.2e} to "
        f"{q_goal.max():.2e} (best {grid[q_goal.argmax()].tolist()})"
    )
    print(
        "| features | m | bandwidth | LayerNorm | fit RMS | greedy at the hover | greedy return | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|")

    def report(label, q_fn, rms, t0):
        """One row: the fit, the greedy action at the hover and the greedy policy's return."""
        greedy = GreedyPolicy(q_fn, args.grid)
        at_goal = greedy(x_goal)[0].tolist()
        policy = TensorDictModule(Hold(greedy, args.repeat), in_keys=["state"], out_keys=["action"])
        ret = evaluate_policy(policy, evaluation, **kw).mean
        print(
            f"| {label} | {rms:.4f} | ({at_goal[0]:+.2f}, {at_goal[1]:+.2f}) | {ret:.3f} "
            f"| {time.perf_counter() - t0:.0f} |",
            flush=True,
        )

    if args.mlp_steps:
        t0 = time.perf_counter()
        q_fn, rms = fit_mlp(decide, s, a, q, args.mlp_steps, args.seed)
        report("mlp [obs(s), a] | 2 x 256 | |", q_fn, rms, t0)
    for kind, m, bw, norm in itertools.product(
        args.features, args.num_features, args.bandwidths, args.normalize
    ):
        t0 = time.perf_counter()
        config = SACConfig(
            system="quadrotor2d",
            features=kind,
            num_features=m,
            bandwidth=bw,
            bandwidth_scales=tuple(args.bandwidth_scales) if args.bandwidth_scales else None,
            seed=args.seed,
        )
        features = make_features(config, decide)
        w, rms = fit_head(features, s, a, target, args.ridge, bool(norm))
        report(
            f"{kind} | {m} | {bw} | {bool(norm)}",
            spectral_q(decide, features, w, bool(norm)),
            rms,
            t0,
        )


if __name__ == "__main__":
    main()
