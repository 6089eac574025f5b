"""The near-optimal model-based reference of issue #11: cross-entropy MPC on the true model.

Runs ``cem-mpc`` with a large budget (horizon = the whole remaining episode, 1024 sequences x
6 iterations per control step) on the evaluation protocol (50 fixed starts) and prints the
return, for the systems and noise levels given. One thread; about 13 min (sigma 0) and 18 min
(sigma 1) for the cart-pole on a 2-core box with the other core busy.

    python benchmarks/reference_mpc.py [--systems cartpole] [--sigmas 0 1] [--samples 1024]
"""

import argparse
import time

import torch

from sdec_trl import make_system
from sdec_trl.baselines import make_controller
from sdec_trl.evaluation import evaluate_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=["cartpole"])
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 1.0])
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--samples", type=int, default=1024)
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--elites", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    options = dict(
        horizon=args.horizon, samples=args.samples, iterations=args.iterations,
        elites=args.elites, noise_correlation=0.95, init_std=1.0,
    )  # fmt: skip
    for name in args.systems:
        for sigma in args.sigmas:
            system = make_system(name, sigma)
            t0 = time.time()
            policy = make_controller("cem-mpc", system, **options)
            result = evaluate_policy(policy, system, num_episodes=args.episodes)
            print(
                f"{name} sigma={sigma:g} cem-mpc {options}: {result.mean:.1f} +- "
                f"{result.std:.1f} ({time.time() - t0:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
