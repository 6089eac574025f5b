"""Fault injection: a training process SIGKILLed at random points (during collection, during an
update, half-way through a checkpoint write), resumed after each kill, ends with the same
weights, the same CSV files and the same evaluations as a straight run; no kill leaves a folder
that neither ``--resume`` nor ``eval`` can use."""

import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sdec_trl.cli import main
from sdec_trl.training import RunDirectory

from .test_run_folder import CLI_TINY, assert_same_logs

RUNNER = Path(__file__).with_name("_fault_runner.py")
STEPS = 1200
ARGS = ["--steps", str(STEPS), *CLI_TINY, "--checkpoint-every", "200"]


def killed(where: str, n: int, out: Path, *extra: str) -> int:
    """Runs ``sdec-trl train`` in a subprocess that kills itself at ``where:n``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, str(RUNNER), f"{where}:{n}", "--", "train", *ARGS, "--out", str(out),
         *extra],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert proc.returncode in (0, -signal.SIGKILL), proc.stderr[-3000:]
    return proc.returncode


def assert_usable(out: Path, capsys) -> None:
    """After a kill: the folder is a run that ``eval`` reads (once it has a checkpoint)."""
    run = RunDirectory(out)
    assert run.is_run()
    if run.checkpoint_path.exists():
        assert main(["eval", str(out), "--episodes", "2", "--out", str(out.parent / "e.csv")]) == 0
    capsys.readouterr()


def final_state(out: Path):
    state = RunDirectory(out).load_checkpoint()
    return state["algo"]["loss"], [e["mean"] for e in state["evaluations"]], state["frames"]


def kill_chain(tmp_path, capsys, seed: int, points: list[str]):
    rng = random.Random(seed)
    straight = tmp_path / "straight"
    assert main(["train", *ARGS, "--out", str(straight)]) == 0
    out = tmp_path / "killed"
    kills = 0
    for i, where in enumerate(points):
        n = {"collect": rng.randint(1, 400), "update": rng.randint(1, 400)}.get(
            where, rng.randint(1, 2)
        )
        extra = ["--resume"] if i else []
        kills += killed(where, n, out, *extra) != 0
        assert_usable(out, capsys)
    assert kills >= len(points) - 1  # a point past the end of training lets the run finish
    assert main(["train", *ARGS, "--out", str(out), "--resume"]) == 0
    capsys.readouterr()
    weights_a, evals_a, frames_a = final_state(straight)
    weights_b, evals_b, frames_b = final_state(out)
    assert frames_a == frames_b == STEPS
    assert evals_a == evals_b
    for key in weights_a:
        torch.testing.assert_close(weights_a[key], weights_b[key], rtol=0, atol=0, msg=key)
    assert_same_logs(straight, out)
    assert not list(out.glob("checkpoint.tmp*"))


def test_kills_during_collection_update_and_checkpoint_write_resume_exactly(tmp_path, capsys):
    kill_chain(tmp_path, capsys, seed=0, points=["collect", "update", "checkpoint", "collect"])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_many_random_kills_resume_exactly(tmp_path, capsys, seed):
    rng = random.Random(100 + seed)
    points = [rng.choice(["collect", "update", "checkpoint"]) for _ in range(6)]
    kill_chain(tmp_path, capsys, seed=seed, points=points)
