"""Nystrom landmarks against the points a run visited: the share of the kernel they reproduce.

For each run folder given (an SDEC-SAC run with its ``checkpoint.pt``, whose replay buffer holds
every frame the run trained on, in order), ``--points`` of its frames after the warm-up are the
test points ``z = obs(f(s, a))``, and landmarks from each source below are built with the run's
own feature settings (kernel, bandwidth, per-coordinate scales, the reflection symmetry). Each
row prints ``kernel_captured`` at the test points (the mean of ``|varphi(x)|^2 / k(x, x)``, what
the training loop logs as ``diag/kernel_captured``: near 1 where the landmarks cover the points)
and how many of the ``m`` leading eigenvalues of the landmarks' Gram matrix were floored
(``1e-7 lambda_1``; numerically degenerate features):

- ``box``: ``num_landmarks`` uniform in the observation box (``landmark_source="box"``);
- ``box x4``: four times as many from the box, the same ``m`` features;
- ``warm-up``: drawn from the run's own first ``warmup_steps`` frames (random actions), as
  ``landmark_source="warmup"`` draws them (``sdec_trl.training.components.warmup_landmarks``);
- ``replayed``: drawn the same way from replayed frames after the warm-up (not the test
  points): the data's own distribution, a reference of what ``m`` landmarks can capture.

    python benchmarks/landmark_capture.py RUN_DIR [RUN_DIR ...] [--points 4000] [--seed 0]

(a run of restarts: give its ``restart_j`` folders). CPU only, seconds per run.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import warnings
from pathlib import Path

import torch

from sdec_trl import make_system
from sdec_trl.training.checkpoint import load_checkpoint_file
from sdec_trl.training.components import make_features, warmup_landmarks
from sdec_trl.training.config import load_config
from sdec_trl.transforms import SymmetrizedFeatures


def _features(config, system, **changes):
    """The run's critic features (one head) with ``changes`` to its landmark settings."""
    config = dataclasses.replace(config, **changes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        features = make_features(config, system)
    return SymmetrizedFeatures(features) if config.symmetry else features


def _rebuilt(features, state, action, seed):
    """``features`` with landmarks drawn from the frames ``(state, action)``."""
    nystrom, landmarks = warmup_landmarks(features, state, action, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nystrom.set_landmarks(landmarks)
    return features


def _row(name, features, state, action):
    nystrom = getattr(features, "inner", features)
    captured = features.coverage(state, action)["kernel_captured"]
    return f"| {name} | {nystrom.num_landmarks} | {captured:.3f} | {nystrom.num_floored} |"


def capture(run_dir: Path, points: int, seed: int) -> list[str]:
    config = load_config(run_dir / "config.json")
    if config.algo != "sac" or config.features != "nystrom":
        raise SystemExit(f"{run_dir}: not an SDEC-SAC run with Nystrom features.")
    checkpoint = load_checkpoint_file(run_dir / "checkpoint.pt")
    rows = checkpoint["algo"]["replay_buffer"]["rows"]
    frames = int(checkpoint["frames"])
    if frames > rows.shape[0]:
        raise SystemExit(
            f"{run_dir}: the replay buffer holds {rows.shape[0]} of the run's {frames} frames "
            "(it wrapped): its first rows are not the warm-up's."
        )
    state, action = rows["state"][:frames], rows["action"][:frames]
    warmup = config.warmup_steps
    gen = torch.Generator().manual_seed(seed)
    after = warmup + torch.randperm(frames - warmup, generator=gen)
    test, pool = after[:points], after[points:]
    system = make_system(config.system, config.sigma)
    s, a = state[test], action[test]
    out = [
        f"{run_dir} ({config.system}, sigma {config.sigma:g}, {frames} frames, m = "
        f"{config.num_features}, {len(test)} test points after the {warmup} warm-up frames, "
        f"symmetry {config.symmetry})",
        "",
        "| landmarks | n | kernel captured | eigenvalues floored |",
        "|---|---|---|---|",
    ]
    n = config.num_landmarks or config.num_features
    if system.observation_low is not None:
        out.append(_row("box", _features(config, system, landmark_source="box"), s, a))
        box4 = _features(config, system, landmark_source="box", num_landmarks=4 * n)
        out.append(_row("box x4", box4, s, a))
    else:
        out.append("| box | - | (the system has no observation box) | - |")
    pending = _features(config, system, landmark_source="warmup")
    warm = _rebuilt(pending, state[:warmup], action[:warmup], config.seed + 5)
    out.append(_row(f"warm-up ({warmup} frames)", warm, s, a))
    pending = _features(config, system, landmark_source="warmup")
    replayed = _rebuilt(pending, state[pool], action[pool], seed + 1)
    out.append(_row(f"replayed ({len(pool)} frames)", replayed, s, a))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders with a checkpoint.pt")
    parser.add_argument("--points", type=int, default=4000, help="test points per run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the test points' draw")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    print(f"# landmark capture, {now}, torch {torch.__version__}, {args.threads} thread(s)")
    for run_dir in args.runs:
        print()
        print("\n".join(capture(run_dir, args.points, args.seed)))


if __name__ == "__main__":
    main()
