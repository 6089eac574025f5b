"""Algorithm 1 (LSPE + natural policy gradient) on the pendulum: return per iteration and time.

For each noise level and seed, runs ``--iterations`` iterations of Algorithm 1 with the default
NPGConfig (512 random features, a 21-point torque grid, fresh samples every iteration from 100
parallel environments), evaluating the greedy (argmax) policy after every iteration with the
protocol of docs/systems.md. Prints the seed-averaged return and wall-clock time per
iteration.

    python benchmarks/npg_pendulum.py [--iterations 10] [--seeds 0 1 2] [--threads 2]
        [--sigmas 0 1] [--step-size ETA] [--occupancy]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from sdec_trl.training import NPGConfig, NPGTrainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 1.0])
    parser.add_argument("--features", default="rff", choices=["rff", "nystrom"])
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--step-size", type=float, default=None)
    parser.add_argument(
        "--occupancy",
        action="store_true",
        help="sample the discounted occupancy measure (NPGConfig.occupancy)",
    )
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    extra = {} if args.step_size is None else {"step_size": args.step_size}
    if args.occupancy:
        extra["occupancy"] = True
    print(
        f"# pendulum, Algorithm 1 ({args.features}), {args.samples} samples per iteration, "
        f"seeds {args.seeds}, {args.threads} thread(s), torch {torch.__version__}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for sigma in args.sigmas:
            runs = []
            for seed in args.seeds:
                config = NPGConfig(
                    system="pendulum",
                    sigma=sigma,
                    features=args.features,
                    seed=seed,
                    samples_per_iteration=args.samples,
                    total_steps=args.samples * args.iterations,
                    eval_every=args.samples,
                    threads=args.threads,
                    **extra,
                )
                trainer = NPGTrainer(config, Path(tmp) / f"{sigma}_{seed}", progress=False)
                runs.append(trainer.train())
            evals = [r["evaluations"] for r in runs]
            k = min(len(e) for e in evals)
            print(
                f"\n## sigma = {sigma:g} (step size {config.step_size}"
                + (", occupancy sampling" if config.occupancy else "")
                + f", {len(runs)} seeds)"
            )
            print(
                f"{'iteration':>9s} {'frames':>8s} {'return':>8s} {'min seed':>9s} {'time (s)':>9s}"
            )
            for i in range(k):
                mean = sum(e[i]["mean"] for e in evals) / len(evals)
                worst = min(e[i]["mean"] for e in evals)
                t = sum(e[i]["elapsed"] for e in evals) / len(evals)
                print(f"{i + 1:9d} {evals[0][i]['frames']:8d} {mean:8.1f} {worst:9.1f} {t:9.1f}")


if __name__ == "__main__":
    main()
