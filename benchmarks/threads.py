"""The thread-count default on an idle and on a busy machine (issue 15, item 7).

Times ``sdec-trl train --num-features 256 --steps 6000`` (the pendulum, a fresh process each)
with ``--threads 1``, ``--threads 2`` and the default (no flag: the cores idle at start, see
``sdec_trl.training.trainer.resolve_threads``), first on the idle machine, then beside one other
single-threaded training (started 12 s before, killed after). Prints the trainer's own
wall-clock of each run.

    python benchmarks/threads.py
"""

import re
import subprocess
import sys
import tempfile
import time

RUN = ["-m", "sdec_trl.cli", "train", "--num-features", "256", "--steps", "6000", "--no-progress"]
BACKGROUND = ["-m", "sdec_trl.cli", "train", "--steps", "400000", "--threads", "1", "--no-progress"]


def timed(flags, tmp) -> str:
    out = subprocess.run(
        [sys.executable, *RUN, *flags, "--out", f"{tmp}/run", "--overwrite"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    return re.search(r"in ([0-9.]+) s", out).group(1) + " s"


def main() -> None:
    variants = {"--threads 1": ["--threads", "1"], "--threads 2": ["--threads", "2"], "default": []}
    with tempfile.TemporaryDirectory() as tmp:
        timed([], tmp)  # warms torch's compile cache
        for name, flags in variants.items():
            print(f"idle  {name:12s} {timed(flags, tmp)}", flush=True)
        bg = subprocess.Popen(
            [sys.executable, *BACKGROUND, "--out", f"{tmp}/bg", "--overwrite"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            time.sleep(12)
            for name, flags in variants.items():
                print(f"busy  {name:12s} {timed(flags, tmp)}", flush=True)
        finally:
            bg.kill()


if __name__ == "__main__":
    main()
