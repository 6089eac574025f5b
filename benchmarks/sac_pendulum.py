"""SDEC-SAC on the pendulum: evaluation return against environment steps and wall-clock time.

For each noise level and critic (random features, Nystrom, and the MLP-critic SAC baseline of the
same pipeline) and each seed, trains for ``--steps`` environment steps, evaluating every
``--eval-every`` steps with the protocol of docs/systems.md (50 fixed-seed episodes,
deterministic policy). Prints, per (sigma, critic): the return averaged over seeds at every
evaluation, the first evaluation at which the seed-average reaches ``--threshold`` (and the
mean wall-clock time to it, training plus evaluations, from the trainer's start), the final
return, and the update throughput.

    python benchmarks/sac_pendulum.py [--steps 30000] [--seeds 0 1 2] [--threads 2]
        [--sigmas 0 1] [--kinds rff nystrom mlp] [--set FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from sdec_trl.training import SACConfig, SACTrainer
from sdec_trl.training.config import parse_assignments


def run(kind: str, sigma: float, seed: int, args, root: Path) -> dict:
    config = SACConfig(
        system="pendulum",
        sigma=sigma,
        features=kind,
        num_features=args.num_features,
        total_steps=args.steps,
        eval_every=args.eval_every,
        seed=seed,
        threads=args.threads,
        **args.overrides,
    )
    t0 = time.perf_counter()
    trainer = SACTrainer(config, root / f"{kind}_{sigma}_{seed}", progress=False)
    summary = trainer.train()
    wall = time.perf_counter() - t0
    return {
        "kind": kind,
        "sigma": sigma,
        "seed": seed,
        "evaluations": summary["evaluations"],
        "wall_s": wall,
        "updates": trainer.num_updates,
        "elapsed_s": summary["elapsed_s"],
        "eval_s": summary["eval_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 1.0])
    parser.add_argument("--kinds", nargs="+", default=["rff", "nystrom", "mlp"])
    parser.add_argument("--num-features", type=int, default=512)
    parser.add_argument("--threshold", type=float, default=-160.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=None, help="also write all results to this file")
    parser.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="override SACConfig fields, e.g. --set actor_lr=1e-4 num_features=1024",
    )
    args = parser.parse_args()
    args.overrides = parse_assignments(args.set, fields=SACConfig.__dataclass_fields__)
    torch.set_num_threads(args.threads)
    print(
        f"# pendulum SDEC-SAC, {args.steps} env steps, eval every {args.eval_every}, seeds "
        f"{args.seeds}, {args.threads} thread(s), torch {torch.__version__}"
        + (f", overrides {args.overrides}" if args.overrides else "")
    )
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for sigma in args.sigmas:
            for kind in args.kinds:
                runs = [run(kind, sigma, s, args, Path(tmp)) for s in args.seeds]
                results.extend(runs)
                report(kind, sigma, runs, args.threshold)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


def report(kind: str, sigma: float, runs: list[dict], threshold: float) -> None:
    frames = [e["frames"] for e in runs[0]["evaluations"]]
    means = [sum(r["evaluations"][i]["mean"] for r in runs) / len(runs) for i in range(len(frames))]
    times = [
        sum(r["evaluations"][i]["elapsed"] for r in runs) / len(runs) for i in range(len(frames))
    ]
    hit = next((i for i, m in enumerate(means) if m >= threshold), None)
    updates = sum(r["updates"] for r in runs)
    seconds = sum(r["elapsed_s"] - r["eval_s"] for r in runs)
    label = {"rff": "random features", "nystrom": "Nystrom", "mlp": "MLP critic (SAC)"}[kind]
    print(f"\n## sigma = {sigma:g}, {label}, {len(runs)} seeds")
    print("frames   " + " ".join(f"{f:>7d}" for f in frames))
    print("return   " + " ".join(f"{m:7.1f}" for m in means))
    print("time (s) " + " ".join(f"{t:7.1f}" for t in times))
    if hit is None:
        print(f"seed-average never reached {threshold:g} within {frames[-1]} steps")
    else:
        print(
            f"seed-average reached {threshold:g} at {frames[hit]} steps, after {times[hit]:.1f} s (mean over seeds)"
        )
    finals = [r["evaluations"][-1]["mean"] for r in runs]
    print(
        f"final return {sum(finals) / len(finals):.1f} (seeds: {', '.join(f'{f:.1f}' for f in finals)})"
    )
    print(
        f"throughput: {updates / seconds:.0f} updates/s, collection included (evaluations excluded)"
    )


if __name__ == "__main__":
    main()
