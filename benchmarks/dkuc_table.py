"""DKUC (deep Koopman with control + MPC) on the paper's 8 settings (issue #16 item 4).

For each system, noise level and seed: ``sdec-trl train --algo dkuc --system S --sigma X
--seed K`` with the library's defaults and per-system recipe (15,000 environment steps, the
SDEC-SAC default budget), one thread; then the evaluation protocol (50 fixed starts) and the
model's open-loop prediction error on held-out trajectories of the trained controller
(``model/heldout_rmse_k``, the RMS error of the normalised observation k steps ahead). Prints
one line per run, then a table per setting: mean +- std over seeds of the protocol return,
the paper's DKUC number and the zero action on the same starts. Finished runs are reused
(their run folders under ``--out``); a partial one is resumed.

    python benchmarks/dkuc_table.py [--systems pendulum pendubot quadrotor2d cartpole]
        [--sigmas 0 1] [--seeds 0 1 2] [--out runs/dkuc_table] [--set k=v ...]
"""

import argparse
import csv
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from sdec_trl import evaluate_policy, make_system
from sdec_trl.training import DKUCTrainer, read_scalar
from sdec_trl.training.config import parse_assignments
from sdec_trl.training.recipes import make_config

#: the paper's Table I, "Deep Koopman + MPC (DKUC)" (shared/SYSTEMS.md; docs/results.md)
PAPER_DKUC = {
    ("pendulum", 0.0): "-1090 +- 436",
    ("pendulum", 1.0): "-1021 +- 546",
    ("pendubot", 0.0): "-446.0 +- 54.2",
    ("pendubot", 1.0): "-330.8 +- 140.1",
    ("quadrotor2d", 0.0): "-750.8 +- 427.7",
    ("quadrotor2d", 1.0): "-867.0 +- 94.9",
    ("cartpole", 0.0): "-486 +- 189",
    ("cartpole", 1.0): "-774 +- 309",
}


def _zero_action(system):
    policy = TensorDictModule(
        lambda o: torch.zeros(*o.shape[:-1], system.action_dim),
        in_keys=["observation"],
        out_keys=["action"],
    )
    return evaluate_policy(policy, system).mean


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--systems", nargs="+", default=["pendulum", "pendubot", "quadrotor2d", "cartpole"]
    )
    parser.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 1.0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--out", default="runs/dkuc_table")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    extra = parse_assignments(args.set)
    torch.set_num_threads(1)
    out = Path(args.out)
    rows = []
    for system in args.systems:
        for sigma in args.sigmas:
            for seed in args.seeds:
                config = make_config(
                    "dkuc", system=system, sigma=sigma, seed=seed, threads=1, **extra
                )
                run = out / f"{system}_sigma{sigma:g}_seed{seed}"
                resume = (run / "config.json").exists()
                t0 = time.perf_counter()
                trainer = DKUCTrainer(config, run, resume=resume, progress=False)
                summary = trainer.train()
                wall = time.perf_counter() - t0
                heldout = {
                    k: read_scalar(run, f"model/heldout_rmse_{k}")[-1][1] for k in (1, 10, 50)
                }
                row = {
                    "system": system,
                    "sigma": sigma,
                    "seed": seed,
                    "return_mean": summary["final_return_mean"],
                    "return_std": summary["final_return_std"],
                    "frames": summary["frames"],
                    "train_s": summary["elapsed_s"],
                    "wall_s": wall,
                    **{f"heldout_rmse_{k}": v for k, v in heldout.items()},
                }
                rows.append(row)
                print(
                    f"{system} sigma={sigma:g} seed={seed}: {row['return_mean']:.2f} +- "
                    f"{row['return_std']:.2f}, held-out RMSE 1/10/50 steps "
                    f"{heldout[1]:.3f}/{heldout[10]:.3f}/{heldout[50]:.3f}, "
                    f"{summary['elapsed_s']:.0f} s",
                    flush=True,
                )
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "results.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print()
    print(
        "| setting | DKUC (this library), mean +- std over seeds | per seed | held-out RMSE 10 / 50 steps | paper DKUC | zero action |"
    )
    print("|---|---|---|---|---|---|")
    for system in args.systems:
        for sigma in args.sigmas:
            sel = [r for r in rows if r["system"] == system and r["sigma"] == sigma]
            means = torch.tensor([r["return_mean"] for r in sel], dtype=torch.float64)
            spread = float(means.std(unbiased=False)) if len(sel) > 1 else 0.0
            per_seed = ", ".join(f"{r['return_mean']:.1f}" for r in sel)
            h10 = sum(r["heldout_rmse_10"] for r in sel) / len(sel)
            h50 = sum(r["heldout_rmse_50"] for r in sel) / len(sel)
            zero = _zero_action(make_system(system, sigma))
            print(
                f"| {system} sigma={sigma:g} | {float(means.mean()):.2f} +- {spread:.2f} | "
                f"{per_seed} | {h10:.3f} / {h50:.3f} | {PAPER_DKUC.get((system, sigma), '')} | "
                f"{zero:.1f} |"
            )


if __name__ == "__main__":
    main()
