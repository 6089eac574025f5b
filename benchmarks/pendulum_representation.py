"""Can the pendulum's random features hold the optimal value? (issue #11, RESULTS finding 45)

The pendulum's learned policies end 3-6 % from the dynamic-programming optimum, the gap held
by a wrong choice of swing at a few starts (finding 13). This script separates the features
from the fitting loop, as ``benchmarks/drone_representation.py`` does for the drone: it fits
the spectral critic's heads by exact ridge least squares to the *optimal* value and evaluates
the greedy policy of the fitted critic.

The value is that of the stationary dynamic program of the training problem (sigma 0,
``gamma = 0.99``, value iteration on a 241 x 241 grid, ``make_controller("dp", ...,
stationary=True)``), ``V*(x)``. The critic of a config (``make_config("sac", system="pendulum",
...)``, the recipe unless overridden) is ``Q(s, a) = r(s, a) + gamma (w^T psi_bar(obs(f(s,
a))) + b)``; its heads are set to the ridge fit of ``V*`` on ``[psi_bar(obs(x)), 1]`` over
states ``x`` (``--data grid``: every ``--stride``-th point of the DP grid; ``closed-loop``: the
states the DP policy visits from ``--starts`` random starts of generator seed ``--data-seed``,
200 steps each; ``both``: the two together), and the policy is ``argmax_a Q(s, a)`` over
``--actions`` actions (``benchmarks/critic_greedy.py``'s). The features of each data set are
computed once per setting and shared by the ridges. With sigma 0 the critic's ``gamma V(f(s, a))`` is exactly
the Bellman backup of ``V``, so a fit that holds ``V*`` gives a policy near the DP's own.

Prints, per setting, the fit's RMS and its RMS on the closed-loop states (beside ``V*``'s
spread there) and the greedy policy's mean return on the starts of ``--eval-seed`` (never the
protocol's), beside the DP policy's.

    python benchmarks/pendulum_representation.py [--num-features 2048 8192] [--bandwidths 0.5]
        [--ridges 1e-6 1e-4] [--data grid closed-loop] [--eval-seed 7]
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch
from critic_greedy import critic_greedy_policy

from sdec_trl import make_system
from sdec_trl.baselines import make_controller
from sdec_trl.evaluation import evaluate_policy
from sdec_trl.losses import centred_ridge_fit
from sdec_trl.systems.pendulum import sample_initial_state
from sdec_trl.training.recipes import make_config
from sdec_trl.training.registry import get_algorithm

F64 = torch.float64


def grid_states(dp) -> torch.Tensor:
    """The DP grid's states ``[n0 * n1, 2]`` in the order of ``dp.values[0].reshape(-1)``."""
    axes = []
    for i, n in enumerate(dp.grid):
        lo, hi = float(dp.low[i]), float(dp.high[i])
        step = (hi - lo) / (n if dp.periodic[i] else n - 1)
        axes.append(lo + step * torch.arange(n, dtype=F64))
    return torch.cartesian_prod(*axes)


def dp_value(dp, x: torch.Tensor) -> torch.Tensor:
    """``V*`` at states ``x`` ``[N, 2]`` by the DP's bilinear interpolation."""
    index, weight = dp._interpolation(x.to(F64))
    return (dp.values[0].reshape(-1)[index] * weight).sum(-1)


def closed_loop_states(dp, system, starts: int, seed: int) -> torch.Tensor:
    """States the DP policy visits over 200 steps from ``starts`` random starts."""
    x = sample_initial_state(starts, torch.Generator().manual_seed(seed)).to(F64)
    steps = torch.zeros(starts, 1, dtype=torch.int64)
    visited = []
    for _ in range(system.horizon):
        visited.append(x)
        x = system.dynamics(x.float(), dp(x, steps).float()).to(F64)
    return torch.cat(visited)


def state_design(critic, x: torch.Tensor) -> torch.Tensor:
    """``psi_bar(obs(x))`` as the critic's heads read it (after the LayerNorm, before the gain
    and the fixed scale, which ``set_head_weights`` divides out)."""
    z = critic.features.system.observe(x.float())
    psi = critic.features.feature_map(z)
    if critic.normalize:
        psi = torch.nn.functional.layer_norm(psi, (psi.shape[-1],))
    return psi.to(F64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-features", nargs="+", type=int, default=[2048])
    parser.add_argument("--bandwidths", nargs="+", type=float, default=[0.5])
    parser.add_argument("--ridges", nargs="+", type=float, default=[1e-6, 1e-4])
    parser.add_argument("--data", nargs="+", default=["grid", "closed-loop"])
    parser.add_argument("--stride", type=int, default=2, help="every k-th DP grid point")
    parser.add_argument("--starts", type=int, default=100)
    parser.add_argument("--data-seed", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1, help="the features' (the config's) seed")
    parser.add_argument("--actions", type=int, default=201)
    parser.add_argument("--eval-seed", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    system = make_system("pendulum", 0.0)
    t0 = time.perf_counter()
    policy = make_controller("dp", system, discount=system.gamma, stationary=True, tol=1e-3)
    dp = policy.module  # the GridDynamicProgramming inside the TensorDictModule
    print(f"# stationary DP (gamma {system.gamma}) solved in {time.perf_counter() - t0:.0f} s")
    ref = evaluate_policy(policy, system, seed=args.eval_seed).mean
    print(f"# DP policy on the starts of seed {args.eval_seed}: {ref:.2f}")
    probe = closed_loop_states(dp, system, args.starts, args.data_seed + 1)
    v_probe = dp_value(dp, probe)
    data = {}
    if "grid" in args.data or "both" in args.data:
        xg = grid_states(dp).reshape(*dp.grid, 2)[:: args.stride, :: args.stride].reshape(-1, 2)
        data["grid"] = (xg, dp.values[0][:: args.stride, :: args.stride].reshape(-1))
    if "closed-loop" in args.data or "both" in args.data:
        x = closed_loop_states(dp, system, args.starts, args.data_seed)
        data["closed-loop"] = (x, dp_value(dp, x))
    if "both" in args.data:
        x = data["closed-loop"][0]
        data["both"] = (torch.cat([xg, x]), torch.cat([dp_value(dp, xg), data["closed-loop"][1]]))
    data = {k: v for k, v in data.items() if k in args.data}
    print(f"# V* on held-out closed-loop states: std {float(v_probe.std()):.2f}")
    print(
        f"{'m':>6} {'bw':>5} {'data':>11} {'ridge':>8} {'rms':>8} {'held-out':>9} "
        f"{'greedy':>9} {'DP':>9}"
    )
    algorithm = get_algorithm("sac")
    for m, bw in itertools.product(args.num_features, args.bandwidths):
        config = make_config(
            "sac", system="pendulum", sigma=0.0, features="rff", num_features=m,
            bandwidth=bw, seed=args.seed, threads=args.threads,
        )  # fmt: skip
        parts = algorithm.make_components(config, system)
        critic = parts["critic"].module
        params = parts["loss"].qvalue_network_params.get("module")
        heads = params.get(("head", "weight")).shape[0]
        held_design = state_design(critic, probe)
        designs = {name: state_design(critic, x) for name, (x, _) in data.items()}
        for (name, (_, v)), ridge in itertools.product(data.items(), args.ridges):
            w, b = centred_ridge_fit(designs[name], v, ridge)
            critic.set_head_weights(params, w.expand(heads, -1), b.expand(heads, -1))
            fit = designs[name] @ w + b
            held = held_design @ w + b
            greedy = critic_greedy_policy(critic, params, system, args.actions)
            ret = evaluate_policy(greedy, system, seed=args.eval_seed).mean
            print(
                f"{m:>6} {bw:>5g} {name:>11} {ridge:>8.0e} "
                f"{float((fit - v).pow(2).mean().sqrt()):>8.3f} "
                f"{float((held - v_probe).pow(2).mean().sqrt()):>9.3f} {ret:>9.2f} {ref:>9.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
