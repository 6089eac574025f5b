"""Run folders and checkpoints that cannot hurt the user (issue #12, one test per defect)."""

import json
import math
import os
import pickletools
import re
import warnings

import pytest
import torch

from sdec_trl import ControlSystem, make_env, make_system
from sdec_trl.cli import main
from sdec_trl.errors import NonFiniteError
from sdec_trl.training import RunDirectory, SACConfig, SACTrainer, TrainingDivergedError
from sdec_trl.training.checkpoint import CheckpointError, upgrade_checkpoint

from .test_training import tiny

CLI_TINY = [
    "--system", "pendulum", "--num-features", "32", "--warmup", "200", "--num-envs", "4",
    "--eval-every", "400", "--eval-episodes", "4", "--batch-size", "32",
    "--actor-hidden", "32", "32", "--critic-hidden", "32", "32", "--threads", "1",
    "--no-compile", "--no-progress",
]  # fmt: skip


def train_cli(out, *extra, steps=400):
    return main(["train", "--steps", str(steps), *CLI_TINY, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A finished 400-frame run (never modified by the tests: they copy it)."""
    path = tmp_path_factory.mktemp("runs") / "run"
    SACTrainer(tiny(total_steps=400), path, progress=False).train()
    return path


def copy_run(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def snapshot(folder):
    """Every file under ``folder`` with its bytes."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


# ---------------------------------------------------------------------------- 1. safe loading
class _Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_a_malicious_checkpoint_runs_no_code(tmp_path, trained_run, capsys):
    run = copy_run(trained_run, tmp_path / "run")
    pwned = tmp_path / "PWNED"
    evil = tmp_path / "evil.pt"
    torch.save({"config": _Evil(pwned), "frames": 0}, evil)
    assert main(["eval", str(run), "--checkpoint", str(evil), "--episodes", "2"]) == 2
    assert "cannot be loaded safely" in capsys.readouterr().err
    torch.save({"config": _Evil(pwned), "frames": 0}, run / "checkpoint.pt")
    assert main(["eval", str(run), "--episodes", "2"]) == 2
    assert train_cli(run, "--resume", steps=800) == 2
    assert "upgrade-checkpoint" in capsys.readouterr().err
    with pytest.raises(CheckpointError, match="cannot be loaded safely"):
        RunDirectory(run).load_checkpoint()
    assert not pwned.exists()


def test_an_old_pickled_checkpoint_is_refused_then_upgraded_on_request(tmp_path):
    straight = SACTrainer(tiny(), tmp_path / "straight", progress=False)
    straight.train()
    SACTrainer(tiny(total_steps=400), tmp_path / "old", progress=False).train()
    # the format of sdec-trl 0.1: the trainer's state with the replay buffer's own state_dict
    # (the whole 1M-slot storage) and a TensorDict, pickled
    live = SACTrainer(tiny(), tmp_path / "old", resume=True, progress=False)
    old = live.state_dict()
    old["algo"]["replay_buffer"] = live.replay_buffer.state_dict()
    old["version"] = 1
    live.close()
    ckpt = tmp_path / "old" / "checkpoint.pt"
    torch.save(old, ckpt)
    assert ckpt.stat().st_size > 20e6
    with pytest.raises(CheckpointError, match=r"upgrade-checkpoint .* --trust"):
        SACTrainer(tiny(), tmp_path / "old", resume=True, progress=False)
    with pytest.raises(ValueError, match="trust=True"):
        upgrade_checkpoint(ckpt)
    assert main(["upgrade-checkpoint", str(ckpt)]) == 2
    assert main(["upgrade-checkpoint", str(ckpt), "--trust"]) == 0
    assert ckpt.stat().st_size < 2e6
    resumed = SACTrainer(tiny(), tmp_path / "old", resume=True, progress=False)
    resumed.train()
    a, b = straight.loss.state_dict(), resumed.loss.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_checkpoints_load_with_weights_only(tmp_path, trained_run):
    state = torch.load(trained_run / "checkpoint.pt", weights_only=True)
    assert state["format"] == 2 and isinstance(state["config"], dict)


# ---------------------------------------------------------------------------- 2. foreign folders
def test_overwrite_never_deletes_a_folder_that_is_not_a_run(tmp_path, capsys):
    proj = tmp_path / "proj"
    (proj / "src").mkdir(parents=True)
    (proj / "config.json").write_text('{"name": "web-app"}')
    (proj / "src" / "main.py").write_text("x")
    before = snapshot(proj)
    assert train_cli(proj, "--overwrite") == 2
    assert "not a sdec-trl run folder" in capsys.readouterr().err
    assert snapshot(proj) == before
    assert train_cli(proj) == 2
    assert snapshot(proj) == before


def test_overwrite_removes_only_what_a_run_writes(tmp_path, trained_run):
    run = copy_run(trained_run, tmp_path / "run")
    (run / "notes.txt").write_text("mine")
    (run / "logs" / "mine.csv").write_text("keep,me\n")
    assert main(["eval", str(run), "--episodes", "2"]) == 0
    assert (run / "evaluations.csv").exists()
    fresh = SACTrainer(tiny(seed=3, total_steps=400), run, overwrite=True, progress=False)
    assert fresh.frames == 0
    assert (run / "notes.txt").read_text() == "mine"
    assert (run / "logs" / "mine.csv").read_text() == "keep,me\n"
    assert not (run / "evaluations.csv").exists()
    assert not (run / "checkpoint.pt").exists()
    assert RunDirectory(run).log_files() == []
    assert json.loads((run / "config.json").read_text())["seed"] == 3
    fresh.close()


def test_a_run_of_the_previous_release_without_marker_is_recognised(tmp_path, trained_run):
    run = copy_run(trained_run, tmp_path / "run")
    (run / ".sdec-trl-run").unlink()
    assert RunDirectory(run).is_run()
    with pytest.raises(ValueError, match="already holds a sac run"):
        SACTrainer(tiny(), run, progress=False)


# ---------------------------------------------------------------------------- 3, 4. failed launches
@pytest.mark.parametrize(
    "bad",
    [["--actor-activation", "rellu"], ["--device", "cuda:7"], ["--device", "bogus"]],
)
def test_a_bad_setting_leaves_the_old_run_intact(tmp_path, trained_run, bad, capsys):
    run = copy_run(trained_run, tmp_path / "run")
    before = snapshot(run)
    assert train_cli(run, "--overwrite", *bad) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("activation" in err or "device" in err)
    assert snapshot(run) == before


def test_a_failed_launch_leaves_no_folder_behind(tmp_path, capsys):
    out = tmp_path / "new"
    assert train_cli(out, "--actor-activation", "rellu") == 2
    assert not out.exists()
    assert train_cli(out) == 0  # the corrected rerun is not refused


# ---------------------------------------------------------------------------- 5. logs on resume
def test_resume_trims_every_log_to_the_checkpoint(tmp_path, monkeypatch):
    straight = SACTrainer(tiny(), tmp_path / "straight", progress=False)
    straight.train()
    interrupted = SACTrainer(tiny(), tmp_path / "cut", progress=False)
    real_round = interrupted.train_round

    def round_then_stop():
        if interrupted.frames >= 600:  # after the 400-frame checkpoint, rows at 500 and 600
            raise KeyboardInterrupt
        return real_round()

    monkeypatch.setattr(interrupted, "train_round", round_then_stop)
    with pytest.raises(KeyboardInterrupt):
        interrupted.train()
    cut = RunDirectory(tmp_path / "cut")
    with (cut.scalars_path / "train" / "loss_actor.csv").open("a") as fh:
        fh.write("70")  # a line a kill cut short
    assert any("600," in f.read_text() for f in cut.log_files())
    SACTrainer(tiny(), tmp_path / "cut", resume=True, progress=False).train()
    assert_same_logs(tmp_path / "straight", tmp_path / "cut")


def assert_same_logs(a, b):
    """Every CSV file of run ``a`` equals ``b``'s (wall-clock logs: the same steps)."""
    files_a, files_b = RunDirectory(a).log_files(), RunDirectory(b).log_files()
    rel = [str(f.relative_to(a)) for f in files_a]
    assert rel == [str(f.relative_to(b)) for f in files_b]
    assert len(rel) >= 8
    for name, fa, fb in zip(rel, files_a, files_b):
        la, lb = fa.read_text().splitlines(), fb.read_text().splitlines()
        if "/time/" in name:
            assert [x.split(",")[0] for x in la] == [x.split(",")[0] for x in lb], name
        else:
            assert la == lb, name


# ---------------------------------------------------------------------------- 6. nothing to train
@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (
            ["--buffer-size", "10", "--batch-size", "16"],
            r"buffer_size \(10\) must be >= batch_size",
        ),
        (["--steps", "600", "--warmup", "1000"], "before the first gradient update"),
    ],
)
def test_settings_that_would_train_nothing_are_refused(tmp_path, extra, match, capsys):
    assert main(["train", *CLI_TINY, "--out", str(tmp_path / "r"), *extra]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "r").exists()


def test_the_summary_reports_the_updates(tmp_path, capsys):
    assert train_cli(tmp_path / "r") == 0
    assert "(200 updates)" in capsys.readouterr().out


# ---------------------------------------------------------------------------- 7. one-line errors
def test_bad_paths_and_files_give_one_line_errors(tmp_path, trained_run, capsys, monkeypatch):
    file = tmp_path / "file"
    file.write_text("x")
    assert train_cli(file / "run") == 2
    assert "is not a folder" in capsys.readouterr().err
    monkeypatch.setattr(os, "access", lambda *a, **k: False)  # a read-only mount
    assert train_cli(tmp_path / "ro" / "run") == 2
    assert "is not writable" in capsys.readouterr().err
    monkeypatch.undo()
    run = copy_run(trained_run, tmp_path / "run")
    ckpt = run / "checkpoint.pt"
    good = ckpt.read_bytes()
    for content, message in [
        (good[: len(good) // 2], "not a readable checkpoint"),
        (b"", "is empty"),
        (bytes(range(256)) * 40, "not a readable checkpoint"),
        (b"just some text\n", "not a readable checkpoint"),
    ]:
        ckpt.write_bytes(content)
        assert main(["eval", str(run), "--episodes", "2"]) == 2
        assert message in capsys.readouterr().err
        assert train_cli(run, "--resume", steps=800) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    assert main(["eval", str(trained_run), "--checkpoint", str(text), "--episodes", "2"]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
    broken = copy_run(trained_run, tmp_path / "broken")
    (broken / "config.json").write_text("[1, 2]")
    assert main(["eval", str(broken), "--episodes", "2"]) == 2
    assert "must be a JSON object" in capsys.readouterr().err
    assert main(["eval", str(trained_run), "--episodes", "2", "--seed", "-1"]) == 2
    assert "seed must be an integer in [0, 2**64)" in capsys.readouterr().err


@pytest.mark.parametrize("seed", [-1, 2**70, 1.5, True])
def test_make_env_refuses_bad_seeds(seed):
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*64\)"):
        make_env("pendulum", seed=seed)


def test_nystrom_box_must_be_finite():
    from sdec_trl.transforms import NystromFeatures

    system = make_system("pendulum")
    box = ([-1, -1, -math.inf], [1, 1, 8])
    with pytest.raises(ValueError, match="must have finite bounds"):
        NystromFeatures(system, num_features=8, num_landmarks=16, box=box)


# ---------------------------------------------------------------------------- 8. non-finite values
def _mass(reward=None, dynamics=None, horizon=60):
    def f(s, a):
        return torch.stack([s[..., 0] + 0.1 * s[..., 1], s[..., 1] + 0.1 * a[..., 0]], -1)

    def r(s, a):
        return -(s[..., 0] ** 2)

    def s0(batch_size, generator):
        return torch.zeros(batch_size, 2, device=generator.device)

    return ControlSystem(
        name="mass", state_dim=2, action_dim=1, dynamics=dynamics or f, reward=reward or r,
        sample_initial_state=s0, action_low=[-1.0], action_high=[1.0],
        noise_std=[0.0, 0.01], horizon=horizon, dt=0.1,
    )  # fmt: skip


def _late_nan_reward(s, a):
    # finite near the start state (the validation probe), NaN once the mass has moved
    return torch.where(s[..., 0].abs() > 0.02, torch.nan, -(s[..., 0] ** 2))


def test_a_nan_reward_is_an_error_naming_the_reward():
    env = make_env(_mass(reward=_late_nan_reward), num_envs=16, seed=0)
    td = env.reset()
    with pytest.raises(NonFiniteError, match=r"the reward r\(s, a\) of system 'mass'") as info:
        for _ in range(60):
            td["action"] = torch.ones(16, 1)
            td = env.step(td)["next"]
    assert info.value.function == "reward"


def test_non_finite_values_in_training_and_evaluation_name_frame_phase_function(tmp_path):
    system = _mass(reward=_late_nan_reward)
    cfg = tiny(system="mass", eval_every=100_000)
    with pytest.raises(TrainingDivergedError) as info:
        SACTrainer(cfg, tmp_path / "a", system=system, progress=False).train()
    err = info.value
    assert (err.function, err.phase) == ("reward", "training") and err.frame is not None
    assert re.search(r"during training after frame \d+ \(the reward\)", str(err))
    assert "no checkpoint had been written yet" in str(err)

    def nan_dynamics(s, a):  # NaN only away from the start: in evaluation, not in the probe
        nxt = torch.stack([s[..., 0] + 0.1 * s[..., 1], s[..., 1] + 0.1 * a[..., 0]], -1)
        return torch.where(nxt[..., :1].abs() > 0.05, torch.nan, nxt)

    trainer = SACTrainer(tiny(system="mass", total_steps=400), tmp_path / "b",
                         system=_mass(), progress=False)  # fmt: skip
    trainer.train()
    resumed = SACTrainer(tiny(system="mass"), tmp_path / "b", system=_mass(), resume=True,
                         progress=False)  # fmt: skip
    resumed.eval_system = _mass(dynamics=nan_dynamics)
    with pytest.raises(TrainingDivergedError) as info:
        resumed.train()
    err = info.value
    assert (err.function, err.phase) == ("dynamics", "evaluation")
    assert "last good checkpoint is kept at" in str(err)
    assert "during evaluation after frame 800 (the dynamics)" in str(err)


# ---------------------------------------------------------------------------- 9. checkpoint size
def test_checkpoints_hold_only_the_filled_buffer_and_stale_temporaries_go(tmp_path, trained_run):
    size = (trained_run / "checkpoint.pt").stat().st_size
    assert size < 1_000_000, size  # 400 frames (the full 1M-slot storage: 94 MB)
    run = copy_run(trained_run, tmp_path / "run")
    stale = run / "checkpoint.tmp999999999"
    stale.write_bytes(b"partial")
    SACTrainer(tiny(), run, resume=True, progress=False).close()
    assert not stale.exists()


# ---------------------------------------------------------------------------- 10. smaller ones
def test_env_refuses_an_action_of_the_wrong_width():
    env = make_env("pendulum", num_envs=3, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(3, 2)
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 1\) = \(\.\.\., action_dim\)"):
        env.step(td)


def test_dynamics_that_modify_the_state_in_place_are_refused():
    def in_place(s, a):
        s[..., 1] += 0.1 * a[..., 0]
        s[..., 0] += 0.1 * s[..., 1]
        return s

    with pytest.raises(ValueError, match=r"dynamics\(state, action\) modified its input state"):
        _mass(dynamics=in_place)


def test_gym_reset_refuses_a_non_finite_state():
    import gymnasium as gym

    env = gym.make("sdec_trl/Pendulum-v0")
    with pytest.raises(ValueError, match=r"options\['state'\] must be finite"):
        env.reset(options={"state": [float("nan"), 0.0]})


def test_plot_reports_the_file_it_wrote_and_counts_seeds_honestly(tmp_path, trained_run, capsys):
    twin = copy_run(trained_run, tmp_path / "twin")
    assert main(["plot", str(trained_run), str(twin), "--out", str(tmp_path / "curves")]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'curves.png'}"
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    from sdec_trl.training.plotting import _count, group_runs

    (curves,) = group_runs([trained_run, twin]).values()
    assert _count(curves) == "2 runs, seeds 0, 0"


def test_resume_with_fewer_steps_than_trained_is_refused(tmp_path, trained_run, capsys):
    run = copy_run(trained_run, tmp_path / "run")
    before = snapshot(run)
    assert train_cli(run, "--resume", steps=300) == 2
    assert "has trained 400 frames already" in capsys.readouterr().err
    assert snapshot(run) == before
    assert train_cli(run, "--resume", steps=400) == 0  # a finished run resumes to a no-op


def test_resuming_a_decaying_run_with_another_length_warns_that_its_schedule_jumps(tmp_path):
    # lr_decay's cosine runs over total_steps: a longer resume re-times it mid-run (found when a
    # 5,000-step check of a 40,000-step drone run differed from its first update on; finding 56)
    SACTrainer(tiny(lr_decay=0.1), tmp_path / "run", progress=False).train()
    with pytest.warns(
        UserWarning,
        match=r"at 800 frames with total_steps 1600 \(its run had 800\) re-times lr_decay=0.1: "
        r"the learning rates jump from 0.1 to 0.55 times",
    ):
        SACTrainer(tiny(lr_decay=0.1, total_steps=1600), tmp_path / "run", resume=True).close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SACTrainer(tiny(lr_decay=0.1), tmp_path / "run", resume=True, progress=False).close()
        # no checkpoint yet: the resumed run starts over, nothing is re-timed
        SACTrainer(tiny(lr_decay=0.1), tmp_path / "fresh", progress=False).close()
        fresh = tiny(lr_decay=0.1, total_steps=1600)
        SACTrainer(fresh, tmp_path / "fresh", resume=True, progress=False).close()
        SACTrainer(tiny(), tmp_path / "constant", progress=False).train()
        SACTrainer(tiny(total_steps=1600), tmp_path / "constant", resume=True).close()


def test_zero_width_hidden_layers_are_refused():
    with pytest.raises(ValueError, match="critic_hidden must be one or more integer layer widths"):
        SACConfig(critic_hidden=(0,))
    with pytest.raises(ValueError, match="actor_hidden must be one or more integer layer widths"):
        SACConfig(actor_hidden=())


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_over(tmp_path):
    straight = SACTrainer(tiny(), tmp_path / "straight", progress=False)
    straight.train()
    first = SACTrainer(tiny(), tmp_path / "run", progress=False)  # folder written, no checkpoint
    first.close()
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    resumed = SACTrainer(tiny(), tmp_path / "run", resume=True, progress=False)
    resumed.train()
    assert straight.evaluations[-1]["mean"] == resumed.evaluations[-1]["mean"]
    assert_same_logs(tmp_path / "straight", tmp_path / "run")


def test_pickle_is_not_needed_to_read_a_checkpoint(trained_run):
    # the file is a zip of tensors and a data.pkl of plain literals only
    import zipfile

    with zipfile.ZipFile(trained_run / "checkpoint.pt") as zf:
        data = zf.read(next(n for n in zf.namelist() if n.endswith("data.pkl")))
    modules = {
        arg.split()[0]
        for op, arg, _ in pickletools.genops(data)
        if op.name == "GLOBAL"  # torch.save's pickle protocol 2 names every class this way
    }
    assert modules and modules <= {"torch._utils", "torch", "collections"}, modules


def test_cli_resume_keeps_the_runs_own_settings_when_the_recipe_changed(tmp_path, monkeypatch):
    from sdec_trl.training import recipes

    run = tmp_path / "run"
    assert train_cli(run, steps=400) == 0
    first = json.loads((run / "config.json").read_text())
    assert first["bandwidth"] == 0.5  # the pendulum's random-feature recipe
    # the recipe changes after the run was made (a new version of the library)
    changed = {**recipes.RECIPES["sac"], "pendulum": {"rff": {"bandwidth": 2.0}}}
    monkeypatch.setitem(recipes.RECIPES, "sac", changed)
    assert train_cli(run, "--resume", steps=800) == 0  # resumes with its own bandwidth
    after = json.loads((run / "config.json").read_text())
    assert after["bandwidth"] == 0.5 and after["total_steps"] == 800
    assert RunDirectory(run).load_checkpoint(None)["frames"] == 800
    # a flag that changes the run is still refused
    assert train_cli(run, "--resume", "--bandwidth", "2.0", steps=1200) == 2
