"""Choosing the deployed policy on validation starts: ``validation_seed`` and ``best.pt``."""

import pytest

from sdec_trl.cli import main
from sdec_trl.evaluation import EvaluationResult, evaluate_policy
from sdec_trl.training import SACConfig, SACTrainer, read_scalar
from sdec_trl.training.registry import load_run_policy
from tests.test_training import tiny


def _scripted(trainer, validation_returns):
    """Replaces the trainer's evaluations: the protocol's return is ``-frames``, the validation
    starts return the next value of ``validation_returns``."""
    values = iter(validation_returns)

    def evaluate(seed=None):
        mean = -float(trainer.frames) if seed is None else next(values)
        return EvaluationResult(
            returns=[mean] * 4, mean=mean, std=0.0, seconds=0.0, num_episodes=4, episode_length=200
        )

    trainer.evaluate = evaluate


def test_the_best_validation_checkpoint_is_kept_beside_the_latest(tmp_path):
    config = tiny(total_steps=1200, validation_seed=5)
    trainer = SACTrainer(config, tmp_path / "run", progress=False)
    _scripted(trainer, [-5.0, -1.0, float("nan")])  # the second evaluation is the best
    summary = trainer.train()
    frames = [e["frames"] for e in summary["evaluations"]]
    assert len(frames) == 3
    assert summary["best"]["frames"] == frames[1]
    assert summary["best"]["validation_mean"] == -1.0
    assert summary["best"]["mean"] == -frames[1]
    assert read_scalar(tmp_path / "run", "eval/validation_mean")[:2] == [
        (frames[0], -5.0),
        (frames[1], -1.0),
    ]
    # best.pt is the state at that evaluation, checkpoint.pt the last one
    _, _, _, best_frames = load_run_policy(tmp_path / "run", tmp_path / "run" / "best.pt")
    _, _, _, last_frames = load_run_policy(tmp_path / "run")
    assert (best_frames, last_frames) == (frames[1], frames[2])


def test_the_best_checkpoint_holds_the_policy_that_was_validated(tmp_path):
    config = tiny(total_steps=800, validation_seed=5)
    summary = SACTrainer(config, tmp_path / "run", progress=False).train()
    best = summary["best"]
    policy, system, _, frames = load_run_policy(tmp_path / "run", tmp_path / "run" / "best.pt")
    assert frames == best["frames"]
    again = evaluate_policy(policy, system, num_episodes=config.eval_episodes, seed=5)
    assert again.mean == pytest.approx(best["validation_mean"], rel=1e-5)


def test_without_a_validation_seed_nothing_is_chosen(tmp_path):
    summary = SACTrainer(tiny(total_steps=400), tmp_path / "run", progress=False).train()
    assert summary["best"] is None
    assert not (tmp_path / "run" / "best.pt").exists()
    assert read_scalar(tmp_path / "run", "eval/validation_mean") == []


def test_a_non_finite_first_validation_does_not_block_the_later_ones(tmp_path):
    trainer = SACTrainer(tiny(total_steps=800, validation_seed=5), tmp_path / "run", progress=False)
    _scripted(trainer, [float("nan"), -3.0])
    summary = trainer.train()
    assert summary["best"]["frames"] == 800 and summary["best"]["validation_mean"] == -3.0
    assert (tmp_path / "run" / "best.pt").exists()


def test_a_resumed_run_keeps_choosing_against_the_earlier_evaluations(tmp_path):
    first = SACTrainer(tiny(total_steps=800, validation_seed=5), tmp_path / "run", progress=False)
    _scripted(first, [-1.0, -2.0])
    first.train()
    resumed = SACTrainer(
        tiny(total_steps=1200, validation_seed=5), tmp_path / "run", resume=True, progress=False
    )
    _scripted(resumed, [-1.5])  # worse than the first run's best: best.pt stays
    summary = resumed.train()
    assert summary["best"]["validation_mean"] == -1.0
    _, _, _, best_frames = load_run_policy(tmp_path / "run", tmp_path / "run" / "best.pt")
    assert best_frames == summary["best"]["frames"] == 400


def test_overwriting_a_run_removes_its_best_checkpoint(tmp_path):
    SACTrainer(tiny(total_steps=400, validation_seed=5), tmp_path / "run", progress=False).train()
    assert (tmp_path / "run" / "best.pt").exists()
    SACTrainer(tiny(total_steps=400), tmp_path / "run", overwrite=True, progress=False)
    assert not (tmp_path / "run" / "best.pt").exists()


def test_the_validation_seed_is_checked():
    with pytest.raises(ValueError, match=r"validation_seed must differ from eval_seed \(7\)"):
        SACConfig(eval_seed=7, validation_seed=7)
    with pytest.raises(ValueError, match="validation_seed must be an integer >= 0 or None"):
        SACConfig(validation_seed=-1)


def test_cli_eval_best(tmp_path, capsys):
    run = tmp_path / "run"
    SACTrainer(tiny(total_steps=400), run, progress=False).train()
    assert main(["eval", str(run), "--best", "--episodes", "2"]) == 2
    assert "has no best.pt: it is written by runs trained with --validation-seed" in (
        capsys.readouterr().err
    )
    assert main(["eval", str(run), "--best", "--checkpoint", str(run / "checkpoint.pt")]) == 2
    assert "give --best or --checkpoint, not both" in capsys.readouterr().err
    other = tmp_path / "validated"
    small = "--steps 400 --warmup 200 --num-envs 4 --steps-per-round 25 --eval-every 400"
    small += " --eval-episodes 4 --num-features 32 --batch-size 32 --threads 1 --no-compile"
    argv = ["train", "--system", "pendulum", "--out", str(other), "--no-progress"]
    assert main(argv + small.split() + ["--validation-seed", "5"]) == 0
    out = capsys.readouterr().out
    assert "best validation return" in out and "(seed 5) at 400 frames" in out
    assert f"sdec-trl eval {other} --best" in out
    assert main(["eval", str(other), "--best", "--episodes", "2", "--threads", "1"]) == 0
    assert "return" in capsys.readouterr().out
