"""Checkpoint size against run length (issue #12 item 9): the file holds what the replay
buffer holds, not its preallocated capacity.

Trains SDEC-SAC on the pendulum (default settings, no compile, one thread) for each frame
count and prints the size of ``checkpoint.pt`` and of the buffer rows inside it.

    python benchmarks/checkpoint_size.py [--frames 2000 10000]
"""

import argparse
import tempfile
from pathlib import Path

import torch

from sdec_trl.training import SACTrainer
from sdec_trl.training.recipes import make_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[2000, 10000])
    args = parser.parse_args()
    for frames in args.frames:
        config = make_config(
            "sac", system="pendulum", total_steps=frames, eval_every=frames, threads=1,
            compile=False,
        )  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            SACTrainer(config, tmp, progress=False).train()
            path = Path(tmp) / "checkpoint.pt"
            state = torch.load(path, weights_only=True)
            rows = state["algo"]["replay_buffer"]["rows"]["batch_size"][0]
            print(
                f"{frames:6d} frames: checkpoint.pt {path.stat().st_size / 1e6:.2f} MB, "
                f"{rows} buffer rows (capacity {config.buffer_size:,})"
            )


if __name__ == "__main__":
    main()
