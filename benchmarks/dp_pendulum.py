"""The dynamic-programming optimum of the pendulum (issue #14 item 4), on the protocol's starts.

``make_controller("dp", system)``: backward induction over the 200-step episode on a 241 x 241
(theta, theta_dot) grid, 41 actions, 7-node Gauss-Hermite quadrature over the noise, the
greedy policy run on the real dynamics (``--stationary``: also the stationary policy of the
discounted, gamma = 0.99, problem by value iteration, about 1,500 sweeps). Prints the
protocol's mean +- std return (50 fixed starts) and the solve time, per noise level.

    python benchmarks/dp_pendulum.py [--sigmas 0 1] [--grid 241 241] [--actions 41] [--stationary]
"""

import argparse
import time

import torch

from sdec_trl import evaluate_policy, make_system
from sdec_trl.baselines import make_controller


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 1.0])
    parser.add_argument("--grid", nargs=2, type=int, default=[241, 241])
    parser.add_argument("--actions", type=int, default=41)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--stationary", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# grid {args.grid}, {args.actions} actions, {args.threads} thread(s)")
    for sigma in args.sigmas:
        system = make_system("pendulum", sigma)
        variants = [("finite horizon (200 steps, undiscounted)", {})]
        if args.stationary:
            variants.append(
                ("stationary, gamma = 0.99", {"discount": 0.99, "stationary": True, "tol": 1e-3})
            )
        for label, extra in variants:
            t0 = time.perf_counter()
            dp = make_controller("dp", system, grid=tuple(args.grid), actions=args.actions, **extra)
            solve = time.perf_counter() - t0
            result = evaluate_policy(dp, system)
            print(
                f"sigma={sigma:g} {label}: {result.mean:.2f} +- {result.std:.2f} "
                f"(solve {solve:.1f} s, evaluation {result.seconds:.1f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
