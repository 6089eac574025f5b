"""A user's system from the command line, as ``--system package.module:attribute``."""

import json
import textwrap

import pytest

from sdec_trl import ControlSystem, make_system
from sdec_trl.cli import main

MODULE = textwrap.dedent(
    """
    import torch
    from sdec_trl import ControlSystem

    def _f(s, a):
        pos, vel = s.unbind(-1)
        vel = vel + 0.1 * (a[..., 0] - 0.5 * vel)
        return torch.stack([pos + 0.1 * vel, vel], -1)

    def _r(s, a):
        return -(s[..., 0] ** 2) - 0.01 * a[..., 0] ** 2

    def _s0(batch_size, generator):
        return torch.rand(batch_size, 2, generator=generator, device=generator.device) - 0.5

    def mass(sigma=0.0, boxed=True):
        box = dict(observation_low=[-3.0, -3.0], observation_high=[3.0, 3.0]) if boxed else {}
        return ControlSystem(
            name="mass", state_dim=2, action_dim=1, dynamics=_f, reward=_r,
            sample_initial_state=_s0, action_low=[-1.0], action_high=[1.0],
            noise_std=[0.0, 0.01 * sigma], horizon=50, dt=0.1, **box,
        )

    def unboxed(sigma=0.0):
        return mass(sigma, boxed=False)

    SYSTEM = mass(0.0)
    NOT_A_SYSTEM = 3
    """
)

TINY = (
    "--steps 400 --warmup 200 --num-envs 4 --eval-every 400 --eval-episodes 4 "
    "--num-features 32 --batch-size 32 --actor-hidden 32 32 --threads 1 --no-compile "
    "--no-progress"
).split()


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "my_systems.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "my_systems"


def test_make_system_imports_a_factory_or_a_system(user_module):
    noisy = make_system(f"{user_module}:mass", 2.0)
    assert isinstance(noisy, ControlSystem) and noisy.noise_std.tolist() == [0.0, 0.02]
    assert make_system(f"{user_module}:SYSTEM").name == "mass"
    cases = [
        (f"{user_module}:SYSTEM", 1.0, "is a ControlSystem, which carries its own noise"),
        (f"{user_module}:NOT_A_SYSTEM", 0.0, "must be a ControlSystem or a factory"),
        (f"{user_module}:missing", 0.0, "has no 'missing'"),
        ("no_such_module_here:x", 0.0, "cannot import 'no_such_module_here'"),
        ("my systems:x", 0.0, "is not an import path"),
    ]
    for spec, sigma, message in cases:
        with pytest.raises(ValueError, match=message):
            make_system(spec, sigma)


def test_train_eval_and_resume_find_the_system_again(user_module, tmp_path, capsys):
    run = tmp_path / "run"
    spec = f"{user_module}:mass"
    assert main(["train", "--system", spec, "--sigma", "1", "--out", str(run), *TINY]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["system"] == spec and config["sigma"] == 1.0  # the import path is recorded
    assert main(["eval", str(run), "--episodes", "3"]) == 0
    assert "on mass (sigma=1)" in capsys.readouterr().out
    steps = [a if a != "400" else "600" for a in TINY]
    assert (
        main(["train", "--system", spec, "--sigma", "1", "--out", str(run), "--resume", *steps])
        == 0
    )
    assert "for 600 frames" in capsys.readouterr().out


def test_nystrom_on_a_system_without_an_observation_box(user_module, tmp_path, capsys):
    spec = f"{user_module}:unboxed"
    run = tmp_path / "nys"
    args = ["train", "--system", spec, "--features", "nystrom", "--out", str(run), *TINY]
    assert main(args) == 2
    assert "--landmark-low ... --landmark-high" in capsys.readouterr().err
    assert not run.exists()  # the failed construction leaves nothing behind
    box = ["--landmark-low", "-3", "-3", "--landmark-high", "3", "3"]
    assert main([*args, *box]) == 0
    assert json.loads((run / "config.json").read_text())["landmark_low"] == [-3.0, -3.0]
    assert main(["eval", str(run), "--episodes", "2"]) == 0
    # or the landmarks drawn from the warm-up frames: no box needed
    warm = tmp_path / "nys_warmup"
    args = ["train", "--system", spec, "--features", "nystrom", "--out", str(warm), *TINY]
    with pytest.warns(UserWarning, match="were floored"):  # 200 frames of 4 short episodes
        assert main([*args, "--landmark-source", "warmup"]) == 0
    assert json.loads((warm / "config.json").read_text())["landmark_source"] == "warmup"


def test_a_run_of_a_system_given_from_python_says_how_to_evaluate_it(user_module, tmp_path, capsys):
    from sdec_trl.training import SACConfig, SACTrainer

    system = make_system(f"{user_module}:mass")  # handed to the trainer as an object
    config = SACConfig(
        system="mass", total_steps=400, warmup_steps=200, num_envs=4, eval_every=400,
        eval_episodes=2, num_features=32, batch_size=32, actor_hidden=(32, 32), threads=1,
        compile=False,
    )  # fmt: skip
    SACTrainer(config, tmp_path / "py", system=system, progress=False).train()
    assert main(["eval", str(tmp_path / "py")]) == 2
    assert "--system package.module:attribute" in capsys.readouterr().err


def test_the_landmark_box_is_checked_when_the_config_is_built():
    from sdec_trl.training import SACConfig

    box = SACConfig(landmark_low=[-1, -2], landmark_high=(1, 2))
    assert box.landmark_box == ((-1.0, -2.0), (1.0, 2.0))  # tuples of floats, JSON-stable
    cases = [
        (dict(landmark_low=(0.0,)), "must be given together"),
        (dict(landmark_low=(0.0, float("nan")), landmark_high=(1.0, 1.0)), r"landmark_low\[1\]"),
        (dict(landmark_low=3, landmark_high=4), "landmark_low must be a sequence"),
        (dict(landmark_low=(0.0, 1.0), landmark_high=(1.0, 1.0)), "low < high everywhere"),
        (dict(landmark_low=(0.0,), landmark_high=(1.0, 1.0)), "the same length"),
    ]
    for settings, message in cases:
        with pytest.raises(ValueError, match=message):
            SACConfig(**settings)
