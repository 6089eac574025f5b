"""The example scripts run end to end (on a tiny budget)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(script, *args, timeout=600):
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    ).stdout


def test_torchrl_style_training_script_runs_and_evaluates():
    out = run("train_sdec_sac.py", "--steps", "2600", "--num-features", "64")
    assert "2600 frames: return" in out


def test_custom_system_example_trains_on_a_users_system(tmp_path):
    out = run("custom_system.py", "--steps", "2000", "--out", str(tmp_path / "run"))
    assert "final evaluation return" in out
    assert (tmp_path / "run" / "checkpoint.pt").exists()
