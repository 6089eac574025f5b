"""Restarts: independent runs of one configuration, the deployed one chosen on validation starts."""

import csv
import dataclasses

import pytest

from sdec_trl.cli import main
from sdec_trl.evaluation import EvaluationResult, evaluate_policy
from sdec_trl.training import SACConfig, SACTrainer, make_trainer, read_scalar
from sdec_trl.training.registry import load_run_policy
from sdec_trl.training.restarts import (
    RestartsTrainer,
    restart_config,
    restart_folder,
    restart_index,
    restart_seed,
    train_restart,
)
from tests.test_training import tiny


def _rows(run):
    with open(run / "restarts.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_restart_seeds():
    assert restart_seed(3, 0) == 3
    seeds = [restart_seed(0, j) for j in range(1, 6)]
    assert len(set(seeds)) == 5 and all(s > 1000 for s in seeds)  # not the runs of seeds 1, 2..
    assert seeds == [restart_seed(0, j) for j in range(1, 6)]  # reproducible
    assert restart_seed(1, 1) != restart_seed(0, 1)
    config = tiny(seed=4, validation_seed=5, restarts=3)
    assert [restart_index(config, restart_seed(4, j)) for j in range(3)] == [0, 1, 2]
    with pytest.raises(ValueError, match="not the seed of any of the 3 restarts of seed 4"):
        restart_index(config, 5)
    with pytest.raises(ValueError, match="index must be >= 0"):
        restart_seed(0, -1)
    sub = restart_config(config, 2)
    assert (sub.seed, sub.restarts) == (restart_seed(4, 2), 1)
    assert sub.differences(config) == {"seed": (sub.seed, 4)}


def test_the_restart_count_is_checked_at_construction():
    with pytest.raises(ValueError, match="restarts must be an integer >= 1, got 0"):
        SACConfig(restarts=0, validation_seed=5)
    with pytest.raises(ValueError, match="restarts=2 needs validation_seed"):
        SACConfig(restarts=2)
    with pytest.raises(ValueError, match="RestartsTrainer needs restarts >= 2"):
        RestartsTrainer(tiny(validation_seed=5), "unused", progress=False)
    with pytest.raises(ValueError, match="train_restart needs a configuration with restarts >= 2"):
        train_restart(tiny(validation_seed=5), "unused", 0)
    for index in (2, -1, 1.0, True):
        with pytest.raises(ValueError, match=r"index must be an integer in \[0, 2\)"):
            train_restart(tiny(validation_seed=5, restarts=2), "unused", index)


def test_the_restart_best_on_validation_starts_is_deployed(tmp_path, monkeypatch):
    """Scripted evaluations: restart 1's validation return is the best (at its first
    evaluation), the protocol's return is -frames; the protocol never enters the choice."""
    winner = restart_seed(0, 1)

    def evaluate(self, seed=None, policy=None):
        if seed is None:  # the protocol: restart 0 looks best there, and must not be chosen
            mean = 0.0 if self.config.seed == 0 else -float(self.frames)
        else:
            mean = -1.0 if self.config.seed == winner and self.frames == 400 else -5.0
        return EvaluationResult(
            returns=[mean] * 4, mean=mean, std=0.0, seconds=0.0, num_episodes=4, episode_length=200
        )

    monkeypatch.setattr(SACTrainer, "evaluate", evaluate)
    run = tmp_path / "run"
    trainer = make_trainer(tiny(validation_seed=5, restarts=3), run, progress=False)
    assert isinstance(trainer, RestartsTrainer)
    summary = trainer.train()
    assert summary["frames"] == 3 * 800
    assert summary["best"]["restart"] == 1 and summary["best"]["seed"] == winner
    assert summary["best"]["frames"] == 400 and summary["best"]["validation_mean"] == -1.0
    assert summary["best"]["mean"] == -400.0
    assert summary["final_return_mean"] == -800.0  # the chosen restart's last evaluation
    rows = _rows(run)
    assert [r["deployed"] for r in rows] == ["False", "True", "False"]
    assert [int(r["seed"]) for r in rows] == [restart_seed(0, j) for j in range(3)]
    assert [float(r["validation_mean"]) for r in rows] == [-5.0, -1.0, -5.0]
    # the folder's best.pt is restart 1's, and `sdec-trl eval RUN` deploys it
    _, _, config, frames = load_run_policy(run)
    assert (config.restarts, frames) == (3, 400)
    assert all((restart_folder(run, j) / "checkpoint.pt").exists() for j in range(3))
    assert read_scalar(restart_folder(run, 1), "eval/validation_mean")[0] == (400, -1.0)


def test_the_deployed_policy_is_the_validated_one(tmp_path):
    config = tiny(total_steps=400, validation_seed=5, restarts=2)
    summary = RestartsTrainer(config, tmp_path / "run", progress=False).train()
    policy, system, _, frames = load_run_policy(tmp_path / "run")
    best = summary["best"]
    assert frames == best["frames"]
    again = evaluate_policy(policy, system, num_episodes=config.eval_episodes, seed=5)
    assert again.mean == pytest.approx(best["validation_mean"], rel=1e-5)
    others = [r for r in summary["restarts"] if not r["deployed"]]
    assert all(r["validation_mean"] <= best["validation_mean"] for r in others)


def test_restarts_resume_where_they_stopped(tmp_path):
    run = tmp_path / "run"
    first = RestartsTrainer(
        tiny(total_steps=400, validation_seed=5, restarts=2), run, progress=False
    )
    done = first.train()
    stamps = [(restart_folder(run, j) / "checkpoint.pt").stat().st_mtime_ns for j in range(2)]
    # more restarts on resume: the two finished ones are read back, only the third trains
    more = RestartsTrainer(
        tiny(total_steps=400, validation_seed=5, restarts=3), run, resume=True, progress=False
    )
    assert more.elapsed == pytest.approx(sum(r["elapsed_s"] for r in done["restarts"]))
    summary = more.train()
    assert summary["frames"] == 3 * 400 and len(_rows(run)) == 3
    assert [(restart_folder(run, j) / "checkpoint.pt").stat().st_mtime_ns for j in range(2)] == (
        stamps
    )
    keys = ("seed", "frames", "validation_mean", "chosen_frames", "chosen_mean", "final_mean")
    for again, before in zip(summary["restarts"][:2], done["restarts"], strict=True):
        assert {k: again[k] for k in keys} == {k: before[k] for k in keys}  # read back
    # another configuration is refused, as for any run
    with pytest.raises(ValueError, match="comes from another configuration"):
        RestartsTrainer(
            tiny(total_steps=400, validation_seed=5, restarts=3, num_features=16),
            run,
            resume=True,
            progress=False,
        )
    # overwriting with fewer restarts removes the extra restart folders
    RestartsTrainer(
        tiny(total_steps=400, validation_seed=5, restarts=2), run, overwrite=True, progress=False
    ).train()
    assert not restart_folder(run, 2).exists() and len(_rows(run)) == 2


def test_a_single_run_is_not_resumed_as_restarts(tmp_path):
    SACTrainer(tiny(total_steps=400, validation_seed=5), tmp_path / "run", progress=False).train()
    with pytest.raises(ValueError, match="holds a single run"):
        RestartsTrainer(
            tiny(total_steps=400, validation_seed=5, restarts=2),
            tmp_path / "run",
            resume=True,
            progress=False,
        )


def test_cli_train_and_eval_with_restarts(tmp_path, capsys):
    run = tmp_path / "run"
    small = "--steps 400 --warmup 200 --num-envs 4 --steps-per-round 25 --eval-every 400"
    small += " --eval-episodes 4 --num-features 32 --batch-size 32 --threads 1 --no-compile"
    argv = ["train", "--system", "pendulum", "--out", str(run), "--no-progress"]
    assert main(argv + small.split() + ["--restarts", "2"]) == 2
    assert "restarts=2 needs validation_seed" in capsys.readouterr().err
    assert main(argv + small.split() + ["--restarts", "2", "--validation-seed", "5"]) == 0
    out = capsys.readouterr().out
    assert "for 800 frames" in out and "of restart" in out and "of 2 (seed" in out
    assert main(["eval", str(run), "--episodes", "2", "--threads", "1"]) == 0
    assert "return" in capsys.readouterr().out
    # a folder of restarts plots as its restarts' runs: one curve, two seeds
    from sdec_trl.training.plotting import group_runs

    ((label, curves),) = group_runs([run]).items()
    assert "pendulum" in label and len(curves) == 2
    assert main(["plot", str(run), "--out", str(tmp_path / "curve.png")]) == 0
    assert (tmp_path / "curve.png").stat().st_size > 0


def test_a_benchmark_trial_with_restarts(tmp_path):
    from sdec_trl.benchmark import build_grid, run_trial

    (trial,) = build_grid("smoke", methods=["sdec-rff"], sigmas=[0], studies=["table"])
    settings = {**dict(trial.settings), "total_steps": 600, "validation_seed": 5, "restarts": 2}
    trial = dataclasses.replace(trial, settings=tuple(sorted(settings.items())))
    record = run_trial(trial, tmp_path)
    assert record["status"] == "done" and record["frames"] == 1200
    rows = _rows(tmp_path / "runs" / trial.name)
    (deployed,) = [r for r in rows if r["deployed"] == "True"]
    assert record["selected_mean"] == pytest.approx(float(deployed["chosen_mean"]))
    assert float(deployed["validation_mean"]) == max(float(r["validation_mean"]) for r in rows)
    # restarts trained before the trial's launch (a folder of finished restarts, read back)
    # count in its seconds
    for name in ("trial.json", "config.json", ".sdec-trl-run"):  # only the restarts stay
        (tmp_path / "runs" / trial.name / name).unlink()
    again = run_trial(trial, tmp_path)
    assert not again["skipped"] and again["selected_mean"] == record["selected_mean"]
    assert again["wall_s"] >= sum(float(r["elapsed_s"]) for r in rows)
