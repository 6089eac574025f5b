"""Training the DKUC baseline: the trainer, resuming, the CLI and the configuration's checks."""

from __future__ import annotations

import pytest
import torch

from sdec_trl.cli import main
from sdec_trl.training import DKUCConfig, DKUCTrainer, load_run_policy, read_scalar

SMALL = dict(
    system="pendulum",
    num_envs=4,
    warmup_steps=400,
    eval_every=400,
    eval_episodes=4,
    lift_dim=4,
    lift_hidden=(16,),
    batch_size=16,
    prediction_horizon=5,
    mpc_horizon=10,
    updates_per_step=0.1,
    threads=1,
)


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path):
    config = DKUCConfig(total_steps=1200, reset_probability=0.02, **SMALL)
    full = DKUCTrainer(config, tmp_path / "full", progress=False)
    full.train()
    DKUCTrainer(
        DKUCConfig(total_steps=600, reset_probability=0.02, **SMALL),
        tmp_path / "half",
        progress=False,
    ).train()
    resumed = DKUCTrainer(config, tmp_path / "half", resume=True, progress=False)
    resumed.train()
    for a, b in zip(full.model.parameters(), resumed.model.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the interrupted run also evaluated where it stopped (600); the rest is the same
    straight = {e["frames"]: e["mean"] for e in full.evaluations}
    interrupted = {e["frames"]: e["mean"] for e in resumed.evaluations}
    assert sorted(straight) == [400, 800, 1200] and sorted(interrupted) == [400, 600, 800, 1200]
    assert all(straight[f] == interrupted[f] for f in straight)
    steps = [s for s, _ in read_scalar(tmp_path / "half", "model/heldout_rmse_10")]
    assert steps == [400, 600, 800, 1200]


def test_the_model_is_fitted_at_the_end_of_the_warm_up(tmp_path):
    config = DKUCConfig(total_steps=800, goal_weighting=5.0, **SMALL)
    trainer = DKUCTrainer(config, tmp_path, progress=False)
    trainer.train()
    assert trainer.fitted and trainer.updates > 0
    # goal weighting: windows that start at a lower cost weigh more
    windows = trainer._windows(1)[0]
    first = windows["observation"][:, 0]
    cost = trainer.mpc.cost(first, torch.zeros(first.shape[0], 1))
    weight = windows["loss_weight"][:, 0]
    order = cost.argsort()
    assert bool((weight[order][1:] <= weight[order][:-1] + 1e-6).all())
    assert float(weight.max() / weight.min()) > 2.0
    # the cost was fitted to the pendulum's reward: a weight on cos(theta) about upright
    assert float(trainer.mpc.cost.obs_weight[0]) > 0.5
    assert (trainer.model.obs_scale > 0.1).all()  # the normalisation was set from data
    (fit,) = read_scalar(tmp_path, "model/cost_fit_rmse")
    assert fit[0] == 400
    # the evaluated policy is deterministic; the collector's explores around it
    obs = torch.randn(5, 3)
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = TensorDict({"observation": obs}, [5])
    with set_exploration_type(ExplorationType.RANDOM):
        noisy = trainer.explorer(td.clone())["action"]
    plain = trainer.actor(td.clone())["action"]
    assert not torch.equal(noisy, plain)
    assert bool((noisy.abs() <= 2.0).all())


def test_cli_trains_and_evaluates_dkuc(tmp_path, capsys):
    run = tmp_path / "dkuc"
    argv = ["train", "--algo", "dkuc", "--system", "pendulum", "--steps", "800", "--out", str(run)]
    for key in (
        "num_envs",
        "warmup_steps",
        "eval_every",
        "eval_episodes",
        "lift_dim",
        "batch_size",
    ):
        flag = {"warmup_steps": "--warmup"}.get(key, "--" + key.replace("_", "-"))
        argv += [flag, str(SMALL[key])]
    argv += ["--lift-hidden", "16", "--mpc-horizon", "10", "--no-progress", "--threads", "1"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "trained dkuc on pendulum" in out and "run folder" in out
    assert main(["eval", str(run), "--episodes", "3"]) == 0
    assert "dkuc" in capsys.readouterr().out
    policy, system, config, frames = load_run_policy(run)
    assert isinstance(config, DKUCConfig) and frames == 800 and system.name == "pendulum"
    # the restored controller is the trained one (its fitted cost came back with it)
    assert float(policy.module.cost.obs_weight[0]) > 0.5
    assert (
        main(["train", "--algo", "dkuc", "--num-features", "64", "--out", str(tmp_path / "x")]) == 2
    )
    assert "do not apply to --algo dkuc" in capsys.readouterr().err


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(lift_dim=-1), "lift_dim"),
        (dict(lift_hidden=(0,)), "lift_hidden"),
        (dict(prediction_horizon=0), "prediction_horizon"),
        (dict(mpc_horizon=0), "mpc_horizon"),
        (dict(reset_probability=1.0), "reset_probability"),
        (dict(exploration_std=-0.1), "exploration_std"),
        (dict(warmup_steps=0), "warmup_steps"),
        (dict(cost_obs_weights=(1.0, -1.0, 0.0)), r"cost_obs_weights\[1\]"),
        (dict(total_steps=1000, warmup_steps=1000), "ends within the random warm-up"),
    ],
)
def test_the_config_refuses_bad_settings(bad, match):
    with pytest.raises(ValueError, match=match):
        DKUCConfig(**bad)


def test_cost_weights_must_match_the_observation(tmp_path):
    config = DKUCConfig(total_steps=800, cost_obs_weights=(1.0, 0.0), **SMALL)
    with pytest.raises(ValueError, match="one weight per observation coordinate"):
        DKUCTrainer(config, tmp_path, progress=False)
    assert not (tmp_path / "config.json").exists()


def test_a_short_run_balances_the_pendubot_far_better_than_the_zero_action(tmp_path):
    # the pendubot starts near upright; falling scores about -600 on these starts
    from tensordict.nn import TensorDictModule

    from sdec_trl import evaluate_policy, make_system

    config = DKUCConfig(
        system="pendubot",
        total_steps=6000,
        warmup_steps=3000,
        eval_every=6000,
        eval_episodes=10,
        eval_seed=11,
        threads=1,
    )
    summary = DKUCTrainer(config, tmp_path, progress=False).train()
    zero = TensorDictModule(
        lambda o: torch.zeros(*o.shape[:-1], 1), in_keys=["observation"], out_keys=["action"]
    )
    baseline = evaluate_policy(zero, make_system("pendubot"), num_episodes=10, seed=11).mean
    assert baseline < -400
    assert summary["final_return_mean"] > 0.25 * baseline  # at least 4x less cost
