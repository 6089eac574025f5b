"""Model-based baselines on the evaluation protocol: LQR, iLQR (open loop), iLQR-MPC, energy.

For each system, noise level and controller, runs ``evaluate_policy`` (50 fixed-seed episodes,
deterministic policy, undiscounted return at reward scale 1) on ``make_system(name, sigma)`` with
the controller's default options, and prints the mean +- std of the return, the wall-clock
seconds per episode (the 50 episodes run as one batch: batch time / 50), and beside them the
paper's Table I numbers for iLQR and energy-based control (docs/systems.md).

    python benchmarks/baselines.py [--systems ...] [--sigmas 0 1] [--controllers ...]
                                   [--episodes 50] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch

from sdec_trl import make_system
from sdec_trl.baselines import CONTROLLERS, DEFAULT_OPTIONS, controller_applies, make_controller
from sdec_trl.evaluation import EVAL_EPISODES, evaluate_policy

SYSTEMS = ["pendulum", "pendubot", "cartpole", "quadrotor2d"]

#: Table I of the paper (mean, std): iLQR and energy-based control, noiseless and sigma = 1.
PAPER = {
    ("pendulum", 0.0): {"ilqr": "-1084 +- 544", "energy": "-895.8 +- 128"},
    ("pendulum", 1.0): {"ilqr": "-1191 +- 415", "energy": "-1604 +- 288"},
    ("pendubot", 0.0): {"ilqr": "-429.6 +- 113.8", "energy": "-0.797 +- 0.588"},
    ("pendubot", 1.0): {"ilqr": "-1339 +- 605", "energy": "-16.63 +- 5.62"},
    ("quadrotor2d", 0.0): {"ilqr": "-0.973 +- 0.841", "energy": "-322.9 +- 14.6"},
    ("quadrotor2d", 1.0): {"ilqr": "753.7 +- 119.7 (sic)", "energy": "-339.8 +- 35.3"},
    ("cartpole", 0.0): {"ilqr": "-430 +- 87.3", "energy": "-779 +- 247"},
    ("cartpole", 1.0): {"ilqr": "-705 +- 59", "energy": "-694 +- 91"},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=SYSTEMS, choices=SYSTEMS)
    parser.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 1.0])
    parser.add_argument(
        "--controllers", nargs="+", default=list(CONTROLLERS), choices=list(CONTROLLERS)
    )
    parser.add_argument("--episodes", type=int, default=EVAL_EPISODES)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (1 is fastest for these small ops)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"# {args.episodes} episodes per setting (evaluate_policy), {args.threads} thread(s), "
        f"torch {torch.__version__}; s/episode = batch wall-clock / episodes"
    )
    print("# default options per system (sdec_trl.baselines.DEFAULT_OPTIONS):")
    for name in args.systems:
        for ctrl in args.controllers:
            print(f"#   {name:12s} {ctrl:9s} {DEFAULT_OPTIONS.get(name, {}).get(ctrl, {})}")
    header = (
        f"{'system':12s} {'sigma':>5s} {'controller':10s} {'return (mean +- std)':>24s} "
        f"{'s/episode':>10s}  {'paper (same method)':>22s}"
    )
    print(header)
    print("-" * len(header))
    t_all = time.perf_counter()
    for name in args.systems:
        for sigma in args.sigmas:
            system = make_system(name, sigma)
            for ctrl in args.controllers:
                if not controller_applies(ctrl, system):  # the grid DP beyond 2-D states
                    print(f"{name:12s} {sigma:5.1f} {ctrl:10s} not applicable", flush=True)
                    continue
                policy = make_controller(ctrl, system)
                result = evaluate_policy(policy, system, num_episodes=args.episodes)
                paper_key = "ilqr" if ctrl == "ilqr" else ("energy" if ctrl == "energy" else None)
                paper = PAPER.get((name, sigma), {}).get(paper_key, "") if paper_key else ""
                ret = f"{result.mean:.4g} +- {result.std:.3g}"
                print(
                    f"{name:12s} {sigma:5.1f} {ctrl:10s} {ret:>24s} "
                    f"{result.seconds_per_episode:10.3f}  {paper:>22s}",
                    flush=True,
                )
    print(f"# total wall-clock: {time.perf_counter() - t_all:.0f} s")


if __name__ == "__main__":
    main()
