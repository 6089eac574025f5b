"""The sdec-trl command line, end to end."""

import re
import shutil
import subprocess
import sys

import pytest

from sdec_trl.cli import main


def test_systems_lists_the_four_systems(capsys):
    assert main(["systems"]) == 0
    out = capsys.readouterr().out
    for name in ("pendulum", "pendubot", "cartpole", "quadrotor2d"):
        assert re.search(rf"^{name}\s", out, re.M)


def test_rollout_prints_return_statistics(capsys):
    assert main(["rollout", "--system", "pendulum", "--num-envs", "20", "--policy", "zero"]) == 0
    out = capsys.readouterr().out
    match = re.search(r"return (-?[\d.]+) \+- ([\d.]+) over 20 episodes", out)
    assert match
    # a zero torque leaves the pendulum hanging: far below the -200 of a swing-up controller
    assert float(match.group(1)) < -500


def test_bad_input_is_a_clear_error(capsys):
    assert main(["rollout", "--system", "pendulum", "--sigma", "-1"]) == 2
    assert "sigma must be a finite number >= 0" in capsys.readouterr().err
    assert main(["rollout", "--system", "acrobot"]) == 2
    assert "unknown system 'acrobot'" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("sdec-trl") is None, reason="console script not installed")
def test_console_script_runs():
    out = subprocess.run(
        ["sdec-trl", "systems"], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    assert "quadrotor2d" in out


def test_module_entry_point():
    out = subprocess.run(
        [sys.executable, "-m", "sdec_trl.cli", "systems"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    assert "cartpole" in out
