"""The SAC training pipeline: learning, exact resume, run-folder safety, divergence, the CLI."""

import itertools
import json
import math
import os
import tempfile

import pytest
import torch

from sdec_trl import make_system
from sdec_trl.cli import main
from sdec_trl.evaluation import evaluate_policy
from sdec_trl.training import (
    SACConfig,
    SACTrainer,
    TrainingDivergedError,
    read_scalar,
)
from sdec_trl.transforms import NystromFeatures


def tiny(**over):
    kw = dict(
        system="pendulum",
        total_steps=800,
        warmup_steps=200,
        num_envs=4,
        steps_per_round=25,
        eval_every=400,
        eval_episodes=4,
        num_features=32,
        actor_hidden=(32, 32),
        critic_hidden=(32, 32),
        batch_size=32,
        threads=1,
        compile=False,
    )
    kw.update(over)
    return SACConfig(**kw)


def test_short_training_beats_a_random_policy_by_a_wide_margin(tmp_path):
    config = SACConfig(
        system="pendulum",
        sigma=0.0,
        total_steps=4000,
        warmup_steps=500,
        eval_every=4000,
        num_envs=8,
        num_features=256,
        seed=0,
        threads=1,
        compile=False,
    )
    trainer = SACTrainer(config, tmp_path / "run", progress=False)
    summary = trainer.train()
    random_policy = _uniform_policy(make_system("pendulum"))
    baseline = evaluate_policy(random_policy, make_system("pendulum"))
    assert baseline.mean < -1000
    assert summary["final_return_mean"] > baseline.mean + 500
    assert summary["final_return_mean"] > -600


def _uniform_policy(system):
    from tensordict.nn import TensorDictModule

    gen = torch.Generator().manual_seed(0)

    def act(obs):
        u = torch.rand(*obs.shape[:-1], 1, generator=gen)
        return system.action_low.float() + u * (system.action_high - system.action_low).float()

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])


@pytest.mark.parametrize(
    "features, options",
    [
        ("rff", {}),
        ("nystrom", {}),
        ("mlp", {}),
        ("rff", {"critic_fit": "lstsq"}),
        ("rff", {"value_prior": True}),
        ("nystrom", {"landmark_source": "warmup", "total_steps": 600}),
    ],
    ids=["rff", "nystrom", "mlp", "rff-lstsq", "rff-value-prior", "nystrom-warmup-landmarks"],
)
def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path, features, options):
    full = SACTrainer(tiny(features=features, **options), tmp_path / "full", progress=False)
    full.train()
    half = SACTrainer(
        tiny(features=features, **{**options, "total_steps": 400}),
        tmp_path / "half",
        progress=False,
    )
    half.train()
    resumed = SACTrainer(
        tiny(features=features, **options), tmp_path / "half", resume=True, progress=False
    )
    assert resumed.frames == 400
    resumed.train()
    a, b = full.loss.state_dict(), resumed.loss.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    assert [e["mean"] for e in full.evaluations] == [e["mean"] for e in resumed.evaluations]
    assert read_scalar(tmp_path / "full", "eval/return_mean") == read_scalar(
        tmp_path / "half", "eval/return_mean"
    )
    assert read_scalar(tmp_path / "full", "train/loss_qvalue") == read_scalar(
        tmp_path / "half", "train/loss_qvalue"
    )


def test_the_learning_rates_decay_to_lr_decay_and_an_interrupted_run_resumes_exactly(tmp_path):
    """lr_decay: the three learning rates follow the half cosine from 1 to lr_decay over
    total_steps, and a run interrupted half-way resumes on the same schedule, bit for bit."""
    config = tiny(lr_decay=0.2)
    full = SACTrainer(config, tmp_path / "full", progress=False)
    full.train()
    rows = read_scalar(tmp_path / "full", "train/lr_factor")
    frames, factors = [r[0] for r in rows], [r[1] for r in rows]
    expected = [0.2 + 0.8 * 0.5 * (1 + math.cos(math.pi * f / 800)) for f in frames]
    assert factors == pytest.approx(expected, abs=1e-12)
    assert frames[-1] == 800 and factors[-1] == pytest.approx(0.2)
    lrs = [g["lr"] for g in full.optimizer.param_groups]
    base = [config.actor_lr, config.critic_lr, config.alpha_lr]
    assert lrs == pytest.approx([0.2 * lr for lr in base])

    half = SACTrainer(config, tmp_path / "half", progress=False)
    train_round = half.train_round

    def interrupted():
        if half.frames >= 400:  # after the checkpoint of the evaluation at 400 frames
            raise KeyboardInterrupt
        return train_round()

    half.train_round = interrupted
    with pytest.raises(KeyboardInterrupt):
        half.train()
    resumed = SACTrainer(config, tmp_path / "half", resume=True, progress=False)
    assert resumed.frames == 400
    resumed.train()
    a, b = full.loss.state_dict(), resumed.loss.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    assert read_scalar(tmp_path / "full", "train/lr_factor") == read_scalar(
        tmp_path / "half", "train/lr_factor"
    )
    with pytest.raises(ValueError, match=r"lr_decay"):
        tiny(lr_decay=0.0)
    with pytest.raises(ValueError, match=r"lr_decay"):
        tiny(lr_decay=1.5)


def test_run_folder_is_protected(tmp_path):
    SACTrainer(tiny(total_steps=400), tmp_path / "run", progress=False).train()
    with pytest.raises(
        ValueError, match=r"already holds a sac run on 'pendulum'.*--resume.*--overwrite"
    ):
        SACTrainer(tiny(), tmp_path / "run", progress=False)
    with pytest.raises(
        ValueError,
        match=r"another configuration \(features: 'rff' \(checkpoint\) vs 'mlp' \(requested\)\)",
    ):
        SACTrainer(tiny(features="mlp"), tmp_path / "run", resume=True, progress=False)
    with pytest.raises(ValueError, match="mutually exclusive"):
        SACTrainer(tiny(), tmp_path / "run", resume=True, overwrite=True, progress=False)
    with pytest.raises(ValueError, match="cannot resume"):
        SACTrainer(tiny(), tmp_path / "empty", resume=True, progress=False)
    fresh = SACTrainer(tiny(seed=3), tmp_path / "run", overwrite=True, progress=False)
    assert fresh.frames == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["seed"] == 3
    assert read_scalar(tmp_path / "run", "eval/return_mean") == []


def test_non_finite_loss_stops_with_a_clear_message_and_keeps_the_checkpoint(tmp_path):
    trainer = SACTrainer(tiny(total_steps=400), tmp_path / "run", progress=False)
    trainer.train()
    ckpt = tmp_path / "run" / "checkpoint.pt"
    before = ckpt.read_bytes()
    resumed = SACTrainer(tiny(), tmp_path / "run", resume=True, progress=False)
    with torch.no_grad():
        resumed.loss.qvalue_network_params["module", "head", "weight"].fill_(float("nan"))
    with pytest.raises(
        TrainingDivergedError,
        match=r"non-finite loss at update \d+, frame \d+, during training .*last good checkpoint is kept",
    ):
        resumed.train()
    assert ckpt.read_bytes() == before


def test_the_least_squares_critic_fits_the_last_window_of_frames(tmp_path):
    """critic_fit="lstsq": the heads take SGD steps until critic_fit_after frames, then none
    (the critic's learning rate 0: only the fit moves them), and every round's fit draws from
    the last critic_window frames only (here the last round's 100, the buffer wrapped: 800
    frames in 500 slots)."""
    config = tiny(
        critic_fit="lstsq",
        critic_fit_after=400,
        critic_window=100,
        buffer_size=500,
        critic_fit_samples=64,
    )
    trainer = SACTrainer(config, tmp_path / "run", progress=False)
    trainer.train()
    assert trainer.optimizer.param_groups[1]["lr"] == 0.0
    batch = trainer.replay_buffer.sample(32).select(*trainer._in_keys)
    heads = trainer.loss.qvalue_network_params.clone()
    trainer._update(batch)  # a gradient step moves the actor, not the heads
    for key, value in heads.items(True, True):
        assert torch.equal(value, trainer.loss.qvalue_network_params[key]), key
    fitted = read_scalar(tmp_path / "run", "train/fit_residual_rms")
    assert fitted and min(step for step, _ in fitted) > 400  # SGD before critic_fit_after
    assert all(math.isfinite(v) for _, v in fitted)
    storage = trainer.replay_buffer.storage
    recent = storage[torch.arange(700, 800) % 500]["state"]
    older = storage[torch.arange(300, 700) % 500]["state"]
    drawn = trainer._recent_frames()["state"]

    def found(rows, among):
        return (rows[:, None, :] == among[None]).all(-1).any(1)

    assert bool(found(drawn, recent).all()) and not bool(found(drawn, older).any())


def test_the_least_squares_fit_of_independent_heads_trains_on_two_threads(tmp_path):
    """The pendubot's recipe fits two independent heads of 2048 features by least squares; on
    two threads torch's batched LU stopped that run at its first fit (pytorch/pytorch#142815).
    Two heads of 256 features on two threads, a few fits: the run ends with finite fits."""
    config = tiny(
        critic_fit="lstsq",
        critic_fit_after=400,
        independent_heads=True,
        num_features=256,
        threads=2,
    )
    before = torch.get_num_threads()
    try:
        SACTrainer(config, tmp_path / "run", progress=False).train()
    finally:
        torch.set_num_threads(before)
    fitted = read_scalar(tmp_path / "run", "train/fit_residual_rms")
    assert len(fitted) >= 3 and all(math.isfinite(v) for _, v in fitted)


def test_target_critic_moves_every_target_update_every_updates(tmp_path):
    trainer = SACTrainer(tiny(target_update_every=3), tmp_path / "run", progress=False)
    batch = trainer.env.rollout(8, break_when_any_done=False).reshape(-1)
    target = trainer.loss.target_qvalue_network_params
    moved = []
    for _ in range(6):
        before = target.clone()
        trainer._update(batch)
        moved.append(not bool((target == before).all()))
    assert moved == [False, False, True, False, False, True]


def test_config_validation():
    with pytest.raises(
        ValueError,
        match=r"unknown features 'kernel' for sac; expected one of \['rff', 'nystrom', 'mlp'\]",
    ):
        SACConfig(features="kernel")
    with pytest.raises(
        ValueError, match=r"unknown system 'acrobot'.*pass the ControlSystem itself"
    ):
        SACTrainer(SACConfig(system="acrobot"), "/nonexistent/never-created", progress=False)
    # the feature transform checks what it is given, when the trainer builds it
    bad = SACConfig(features="nystrom", num_features=32, num_landmarks=16)
    with pytest.raises(
        ValueError, match=r"num_features \(32\) must not exceed num_landmarks \(16\)"
    ):
        SACTrainer(bad, "/nonexistent/never-created", progress=False)
    with pytest.raises(ValueError, match="sigma must be a finite number >= 0"):
        SACTrainer(SACConfig(sigma=-1.0), "/nonexistent/never-created", progress=False)
    with pytest.raises(ValueError, match=r"kernel_alpha must lie in \[0, 1\)"):
        SACConfig(kernel_alpha=1.0)
    with pytest.raises(ValueError, match="terminate=True is the optional training termination"):
        SACConfig(system="pendulum", terminate=True)
    # a flag spelled as text (the string "False" is truthy): refused, not silently on
    with pytest.raises(ValueError, match=r"symmetry must be True or False, got 'False'"):
        SACConfig(symmetry="False")
    with pytest.raises(ValueError, match=r"compile must be True or False, got 1"):
        SACConfig(compile=1)
    # ... but a run folder whose config.json holds such a string (written by `--set flag=True`
    # before the check) still loads, with the value the run used: the string's truthiness
    from sdec_trl.training.config import config_from_dict

    stored = dict(SACConfig().to_dict(), symmetry="True")
    assert config_from_dict(stored).symmetry is True


def test_reward_scaling_reaches_the_critic_and_not_the_evaluation(tmp_path):
    trainer = SACTrainer(tiny(reward_scale=0.3, total_steps=400), tmp_path / "run", progress=False)
    assert trainer.critic.module.reward_scale == 0.3
    td = trainer.env.rollout(3)
    torch.testing.assert_close(
        td["next", "reward"][..., 0], 0.3 * trainer.train_system.reward(td["state"], td["action"])
    )
    trainer.train()  # the evaluation runs the unscaled system
    assert trainer.eval_system.reward is not None


def test_cli_train_eval_plot_end_to_end(tmp_path, capsys):
    run = tmp_path / "cli_run"
    common = [
        "--system",
        "pendulum",
        "--features",
        "nystrom",
        "--num-features",
        "32",
        "--warmup",
        "200",
        "--num-envs",
        "4",
        "--eval-every",
        "400",
        "--eval-episodes",
        "4",
        "--batch-size",
        "32",
        "--actor-hidden",
        "32",
        "32",
        "--seed",
        "1",
        "--out",
        str(run),
        "--no-progress",
        "--threads",
        "1",
        "--no-compile",
    ]
    args = ["train", "--steps", "400", *common]
    assert main(args) == 0
    assert "final evaluation return" in capsys.readouterr().out
    assert main(args) == 2  # the folder holds a run now
    assert "already holds" in capsys.readouterr().err
    assert main(["train", "--steps", "800", *common, "--resume"]) == 0
    assert read_scalar(run, "eval/return_mean")[-1][0] == 800
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "6"]) == 0
    out = capsys.readouterr().out
    assert "over 6 episodes" in out and "return" in out
    rows = (run / "evaluations.csv").read_text().splitlines()
    assert rows[0].startswith("time,source,system,sigma,episodes,mean,std") and len(rows) == 2
    png = tmp_path / "curves.png"
    assert main(["plot", str(run), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main(["train", "--features", "kernel", "--out", str(tmp_path / "x")]) == 2
    assert "unknown features 'kernel'" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nothing")]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_bandwidth_scales_reach_the_features_and_are_checked(tmp_path):
    trainer = SACTrainer(
        tiny(bandwidth_scales=(1.0, 1.0, 8.0), total_steps=400), tmp_path / "run", progress=False
    )
    trainer.train()  # float32 features with the float64 scales
    assert read_scalar(tmp_path / "run", "diag/z_std_max")
    features = trainer.critic.module.features
    torch.testing.assert_close(
        features.coordinate_scale, torch.tensor([1.0, 1.0, 8.0], dtype=torch.float64)
    )
    with pytest.raises(ValueError, match="coordinate_scale must be 3 positive finite numbers"):
        SACTrainer(tiny(bandwidth_scales=(1.0, 2.0)), tmp_path / "bad", progress=False)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="bandwidth_scales must be positive finite numbers"):
        SACConfig(bandwidth_scales=(1.0, -2.0, 1.0))


def test_recipes_apply_before_the_flags(monkeypatch):
    from sdec_trl.training import recipes

    monkeypatch.setitem(
        recipes.RECIPES["sac"],
        "pendubot",
        {"*": {"num_features": 1024, "batch_size": 512}, "nystrom": {"num_features": 2048}},
    )
    assert recipes.make_config("sac", system="pendubot").num_features == 1024
    assert recipes.make_config("sac", system="pendubot", features="nystrom").num_features == 2048
    config = recipes.make_config("sac", system="pendubot", batch_size=64)
    assert (config.batch_size, config.num_features) == (64, 1024)
    assert SACConfig(system="pendubot").num_features == 512  # the dataclass alone: no recipe
    assert "sac pendubot nystrom: num_features=2048" in recipes.recipes_help()
    with pytest.raises(ValueError, match=r"unknown setting\(s\) \['num_featurs'\]"):
        recipes.make_config("sac", num_featurs=3)


def test_a_recipe_entry_for_one_noise_level_applies_at_that_level_only(monkeypatch):
    from sdec_trl.training import recipes

    monkeypatch.setitem(
        recipes.RECIPES["sac"],
        "pendubot",
        {
            "*": {"num_features": 1024},
            ("*", 1.0): {"batch_size": 512},
            "rff": {"actor_horizon": 3},
            ("rff", 0.0): {"actor_horizon": 5, "num_features": 256},
        },
    )
    at = {s: recipes.make_config("sac", system="pendubot", sigma=s) for s in (0, 0.0, 1.0, 0.5)}
    assert (at[0].actor_horizon, at[0].num_features, at[0].batch_size) == (5, 256, 256)
    assert at[0.0] == at[0]  # an integer noise level finds the float key
    assert (at[1.0].actor_horizon, at[1.0].num_features, at[1.0].batch_size) == (3, 1024, 512)
    assert (at[0.5].actor_horizon, at[0.5].num_features, at[0.5].batch_size) == (3, 1024, 256)
    nystrom = recipes.make_config("sac", system="pendubot", sigma=0.0, features="nystrom")
    assert (nystrom.actor_horizon, nystrom.num_features) == (1, 1024)  # not the rff's level
    flag = recipes.make_config("sac", system="pendubot", sigma=0.0, actor_horizon=1)
    assert flag.actor_horizon == 1  # a flag still overrides
    assert "sac pendubot rff at sigma=0: actor_horizon=5, num_features=256" in (
        recipes.recipes_help()
    )
    # the drone's look-ahead at sigma 0 was such an entry and is not (findings 48-50)
    assert recipes.make_config("sac", system="quadrotor2d", sigma=0.0).actor_horizon == 1
    # the cart-pole's actor through 50 model steps: both feature kinds, not the MLP critic
    # (findings 37 and 62)
    for features, horizon in (("rff", 50), ("nystrom", 50), ("mlp", 1)):
        for sigma in (0.0, 1.0):
            config = recipes.make_config("sac", system="cartpole", sigma=sigma, features=features)
            assert config.actor_horizon == horizon
            # and the Nystrom landmarks from the warm-up frames (finding 63)
            assert config.landmark_source == ("warmup" if features == "nystrom" else "box")


def test_recipes_that_deploy_the_best_of_three_restarts(tmp_path):
    from sdec_trl.training import RestartsTrainer, make_trainer
    from sdec_trl.training.recipes import make_config

    for sigma in (0.0, 1.0):
        config = make_config("sac", system="quadrotor2d", sigma=sigma)
        assert (config.restarts, config.validation_seed) == (3, 7)  # finding 52
        nystrom = make_config("sac", system="quadrotor2d", features="nystrom", sigma=sigma)
        assert (nystrom.restarts, nystrom.validation_seed) == (3, 7)  # findings 53, 54
        # the pendubot's Nystrom landmarks from the warm-up frames at sigma 1 only (finding 64)
        pendubot = make_config("sac", system="pendubot", sigma=sigma, features="nystrom")
        assert (pendubot.restarts, pendubot.symmetry) == (3, True)
        assert pendubot.landmark_source == ("warmup" if sigma == 1.0 else "box")
        assert nystrom.symmetry is (sigma == 1.0)  # finding 56
        assert nystrom.landmark_low is not None  # the kind's own entry still applies
    mlp = make_config("sac", system="quadrotor2d", features="mlp")
    assert (mlp.restarts, mlp.validation_seed) == (1, None)
    # the pendubot's random features take them at sigma 1 (finding 55) and 0 (finding 59)
    for sigma in (0.0, 1.0):
        pendubot = make_config("sac", system="pendubot", sigma=sigma)
        assert (pendubot.restarts, pendubot.validation_seed) == (3, 7)
        assert pendubot.symmetry and pendubot.critic_fit == "lstsq"
    assert make_config("sac", system="pendubot", sigma=0.5).restarts == 1
    # and its Nystrom features the reflection symmetry and three restarts at both (findings
    # 59 and 60)
    for sigma in (0.0, 1.0):
        pendubot_nystrom = make_config("sac", system="pendubot", sigma=sigma, features="nystrom")
        assert pendubot_nystrom.symmetry and pendubot_nystrom.critic_fit == "lstsq"
        assert (pendubot_nystrom.restarts, pendubot_nystrom.validation_seed) == (3, 7)
    nystrom_between = make_config("sac", system="pendubot", sigma=0.5, features="nystrom")
    assert nystrom_between.restarts == 1 and nystrom_between.symmetry
    # DKUC takes none: on the cart-pole they would spend 3 x SDEC's budget (finding 61)
    for system in ("pendulum", "cartpole"):
        for sigma in (0.0, 1.0):
            dkuc = make_config("dkuc", system=system, sigma=sigma)
            assert (dkuc.restarts, dkuc.validation_seed) == (1, None)
    unsymmetric = make_config("sac", system="pendubot", features="nystrom", symmetry=False)
    assert not unsymmetric.symmetry  # an argument still overrides the recipe
    with pytest.raises(ValueError, match="restarts=3 needs validation_seed"):
        make_config("sac", system="quadrotor2d", validation_seed=None)
    small = dict(total_steps=300, warmup_steps=100, num_envs=4, eval_every=300, threads=1)
    config = make_config("sac", system="quadrotor2d", compile=False, **small)
    trainer = make_trainer(config, tmp_path / "run", progress=False)
    assert isinstance(trainer, RestartsTrainer)
    trainer.close()
    with pytest.raises(ValueError, match="SACTrainer trains one run"):
        SACTrainer(config, tmp_path / "other", progress=False)


@pytest.mark.parametrize("symmetry", [False, True], ids=["plain", "symmetry"])
def test_landmarks_from_the_warmup_are_its_points_and_every_copy_of_them(tmp_path, symmetry):
    cfg = tiny(
        system="cartpole", features="nystrom", landmark_source="warmup", symmetry=symmetry,
        total_steps=300, eval_every=10_000,
    )  # fmt: skip
    trainer = SACTrainer(cfg, tmp_path / "run", progress=False)
    features = trainer.critic.module.features
    nystrom = features.inner if symmetry else features
    box = nystrom.landmarks.clone()
    seen = []
    step = trainer._step  # the first update already sees the drawn landmarks
    trainer._step = lambda *a, **k: (seen.append(nystrom.landmarks.clone()), step(*a, **k))[1]
    trainer.train()
    assert trainer.num_updates > 0 and not trainer._landmarks_pending
    torch.testing.assert_close(seen[0], nystrom.landmarks, rtol=0, atol=0)
    assert not torch.equal(box, nystrom.landmarks)
    # each landmark is the point obs(f(s, a)) of a warm-up frame (or its reflection)
    warm = trainer.replay_buffer[: cfg.warmup_frames]
    z = features.next_point(warm.get("state"), warm.get("action"))
    pool = torch.cat([z, z * features.signs]) if symmetry else z
    gap = torch.cdist(nystrom.landmarks, pool, compute_mode="donot_use_mm_for_euclid_dist")
    assert float(gap.min(1)[0].max()) == 0.0
    rebuilt = NystromFeatures(
        make_system("cartpole"), 32, landmarks=nystrom.landmarks, seed=cfg.seed + 1
    )
    torch.testing.assert_close(nystrom.projection, rebuilt.projection, rtol=0, atol=0)
    # the loss's copies (critic and target parameters, what a checkpoint stores) agree
    key = ("module", "features", *(("inner",) if symmetry else ()), "landmarks")
    for stack in (trainer.loss.qvalue_network_params, trainer.loss.target_qvalue_network_params):
        for copy in stack.get(key):
            torch.testing.assert_close(copy, nystrom.landmarks, rtol=0, atol=0)
    # they cover the visited points better than the observation box's landmarks
    late = trainer.replay_buffer[cfg.warmup_frames :]
    drawn = features.coverage(late.get("state"), late.get("action"))["kernel_captured"]
    nystrom.set_landmarks(box)
    assert drawn > features.coverage(late.get("state"), late.get("action"))["kernel_captured"]


def test_landmarks_from_the_warmup_are_refused_where_they_cannot_be_drawn():
    with pytest.raises(ValueError, match="needs features='nystrom', got 'rff'"):
        SACConfig(features="rff", landmark_source="warmup")
    with pytest.raises(ValueError, match="landmark_source must be 'box' or 'warmup'"):
        SACConfig(features="nystrom", landmark_source="buffer")
    with pytest.raises(ValueError, match="give one or the other"):
        SACConfig(
            system="pendulum", features="nystrom", landmark_source="warmup",
            landmark_low=(-1.0, -1.0, -8.0), landmark_high=(1.0, 1.0, 8.0),
        )  # fmt: skip
    with pytest.raises(ValueError, match="raise warmup_steps to at least 512"):
        SACConfig(features="nystrom", num_features=512, warmup_steps=300, landmark_source="warmup")
    from sdec_trl.training.components import warmup_landmarks

    system = make_system("cartpole")
    features = NystromFeatures(system, 8, num_landmarks=16, seed=0)
    state = system.sample_initial_state(15, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="needs at least num_landmarks = 16 points, got 15"):
        warmup_landmarks(features, state, torch.zeros(15, 1), seed=0)


def test_the_drones_nystrom_recipe_draws_landmarks_that_cover_the_hover():
    # drawn from the observation box, 512 landmarks reproduce about 2 % of the kernel about
    # the hover (finding 28); the recipe's box about the "near" region reproduces most of it
    from sdec_trl.systems.quadrotor2d import HOVER_STATE
    from sdec_trl.training.components import make_features
    from sdec_trl.training.recipes import make_config

    system = make_system("quadrotor2d")
    gen = torch.Generator().manual_seed(0)
    spread = torch.tensor([0.4, 1.0, 0.4, 1.0, 0.4, 2.0])
    state = torch.tensor(HOVER_STATE) + (torch.rand(256, 6, generator=gen) - 0.5) * spread
    action = torch.zeros(256, 2)
    captured = {}
    for name, box in (
        ("recipe", {}),
        ("observation box", dict(landmark_low=None, landmark_high=None)),
    ):
        config = make_config("sac", system="quadrotor2d", features="nystrom", **box)
        if box:  # construction warns: the starts are as uncovered as the hover
            with pytest.warns(UserWarning, match=r"reproduce \d\.\d% of the kernel at system"):
                features = make_features(config, system)
        else:  # an error if it warned (filterwarnings = error)
            features = make_features(config, system)
        captured[name] = features.coverage(state, action)["kernel_captured"]
    assert captured["recipe"] > 0.8 and captured["observation box"] < 0.1, captured


def test_the_cli_trains_with_the_systems_recipe_and_flags_override_it(tmp_path):
    from sdec_trl.training.recipes import recipe

    common = ["--steps", "300", "--warmup", "100", "--num-envs", "4", "--eval-every", "300",
              "--eval-episodes", "2", "--num-features", "32", "--batch-size", "32",
              "--actor-hidden", "32", "32", "--threads", "1", "--no-compile", "--no-progress"]  # fmt: skip
    expected = recipe("sac", "pendubot", "rff")
    assert expected  # the pendubot has a recipe
    assert main(["train", "--system", "pendubot", *common, "--out", str(tmp_path / "a")]) == 0
    stored = json.loads((tmp_path / "a" / "config.json").read_text())
    for key, value in expected.items():
        assert stored[key] == (list(value) if isinstance(value, tuple) else value), key
    args = [
        "train",
        "--system",
        "pendubot",
        *common,
        "--no-terminate",
        "--out",
        str(tmp_path / "b"),
    ]
    assert main(args) == 0
    assert json.loads((tmp_path / "b" / "config.json").read_text())["terminate"] is False


@pytest.mark.slow
@pytest.mark.parametrize(
    "system",
    [
        "pendubot",
        pytest.param(
            "cartpole",
            marks=pytest.mark.xfail(
                strict=True,
                reason="issue 11: no cart-pole setting found that beats zero force clearly",
            ),
        ),
        "quadrotor2d",
        "quadrotor2d:nystrom",  # its landmarks from the near box (finding 28)
    ],
)
def test_each_recipe_beats_the_zero_action_in_a_short_run(tmp_path, system):
    from tensordict.nn import TensorDictModule

    from sdec_trl.training.recipes import make_config

    system, _, features = system.partition(":")  # "system" or "system:feature kind"
    kind = {"features": features} if features else {}
    # one run of the recipe (the drone's deploys the best of three: tests/test_restarts.py)
    config = make_config(
        "sac", system=system, total_steps=20_000, eval_every=20_000, threads=1, restarts=1, **kind
    )
    summary = SACTrainer(config, tmp_path / "run", progress=False).train()
    width = make_system(system).action_dim
    zero = TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], width),
        in_keys=["observation"],
        out_keys=["action"],
    )
    baseline = evaluate_policy(zero, make_system(system))
    assert summary["final_return_mean"] > baseline.mean + 0.5 * abs(baseline.mean)


def test_default_threads_take_the_idle_cores(monkeypatch):
    from sdec_trl.training import trainer as trainer_module

    before = torch.get_num_threads()
    try:
        busy = trainer_module._busy_cores()
        assert busy is None or 0.0 <= busy <= (os.cpu_count() or 1) + 1e-6
        monkeypatch.setattr(trainer_module.os, "cpu_count", lambda: 2)
        torch.set_num_threads(2)
        monkeypatch.setattr(trainer_module, "_busy_cores", lambda: 1.1)  # one core taken
        assert trainer_module.resolve_threads(None) == 1 == torch.get_num_threads()
        torch.set_num_threads(2)
        monkeypatch.setattr(trainer_module, "_busy_cores", lambda: 0.05)  # idle
        assert trainer_module.resolve_threads(None) == 2
        monkeypatch.setattr(trainer_module, "_busy_cores", lambda: 2.0)  # all taken: still one
        assert trainer_module.resolve_threads(None) == 1
        torch.set_num_threads(2)
        monkeypatch.setattr(trainer_module, "_busy_cores", lambda: None)  # unreadable
        assert trainer_module.resolve_threads(None) == 2
        assert trainer_module.resolve_threads(3) == 3 == torch.get_num_threads()  # as given
    finally:
        torch.set_num_threads(before)


def test_n_step_returns_sum_the_discounted_rewards_up_to_the_bootstrap_state():
    from sdec_trl.training.sac import SACTrainer

    n, gamma = 4, make_system("pendulum").gamma
    cfg = SACConfig(system="pendulum", sigma=1.0, total_steps=400, warmup_steps=200, num_envs=2,
                    eval_every=400, eval_episodes=2, num_features=32, batch_size=32,
                    actor_hidden=(16, 16), threads=1, compile=False, n_steps=n)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        trainer = SACTrainer(cfg, tmp, progress=False)
        b = next(trainer._batches)  # [envs, T], one collection round
        steps = b["steps_to_next_obs"].reshape(b.shape)
        reward = b["next", "original_reward"].reshape(b.shape).double()
        T = b.shape[1]
        for t in range(T):
            k = min(n, T - t)  # a round's last steps look ahead less (no episode ends here)
            assert bool((steps[:, t] == k).all())
            want = sum(gamma**j * reward[:, t + j] for j in range(k))
            torch.testing.assert_close(b["next", "reward"].reshape(b.shape)[:, t].double(), want)
            if t + k < T:  # the bootstrap state is the state k steps later
                torch.testing.assert_close(b["next", "state"][:, t], b["state"][:, t + k])
        summary = trainer.train()  # and the updates run on these batches
        assert summary["frames"] == 400
    with pytest.raises(ValueError, match="n_steps"):
        SACConfig(n_steps=0)


def _drone_trainer(tmp_path, **options):
    """A small drone trainer with termination and the training ``options`` (not trained)."""
    config = SACConfig(
        system="quadrotor2d",
        terminate=True,
        num_features=16,
        total_steps=1100,
        num_envs=2,
        compile=False,
        **options,
    )
    return SACTrainer(config, tmp_path / "run", progress=False)


def test_failure_reward_reaches_the_training_system_only(tmp_path):
    with pytest.raises(ValueError, match=r"failure_reward=-1\.0 needs terminate=True"):
        SACConfig(system="quadrotor2d", failure_reward=-1.0)
    with pytest.raises(ValueError, match="failure_reward must be a finite float"):
        SACConfig(system="quadrotor2d", terminate=True, failure_reward=float("-inf"))
    trainer = _drone_trainer(tmp_path, failure_reward=-2.0)
    try:
        assert trainer.train_system.termination_reward == -2.0
        assert trainer.train_system.has_termination
        assert not trainer.eval_system.has_termination  # the protocol is unchanged
    finally:
        trainer.close()


def test_the_drones_training_cost_and_failure_region_reach_the_training_system_only(tmp_path):
    with pytest.raises(ValueError, match=r"training_cost=1\.0 is an option of quadrotor2d"):
        SACConfig(system="pendubot", training_cost=1.0)
    with pytest.raises(ValueError, match="failure_region='near' needs terminate=True"):
        SACConfig(system="quadrotor2d", failure_region="near")
    with pytest.raises(ValueError, match="training_cost must be a finite float >= 0"):
        SACConfig(system="quadrotor2d", training_cost=-1.0)
    from sdec_trl.cli import build_parser

    args = build_parser().parse_args(
        ["train", "--system", "quadrotor2d", "--training-cost", "30", "--failure-region", "near"]
    )
    assert (args.training_cost, args.failure_region) == (30.0, "near")
    trainer = _drone_trainer(tmp_path, training_cost=30.0, failure_region="near")
    try:
        tilted = torch.tensor([[0.0, 0.0, 0.5, 0.0, 0.9, 0.0]])  # 52 degrees
        hover = trainer.eval_system.target_action[None].float()
        assert bool(trainer.train_system.is_failure(tilted))  # the "near" region
        assert not trainer.eval_system.has_termination  # the protocol is unchanged
        assert float(trainer.eval_system.reward(tilted, hover)) == 0.0  # the drone's own reward
        assert float(trainer.train_system.reward(tilted, hover)) < -0.2  # 30 x 0.01 x 0.9^2
    finally:
        trainer.close()


def test_training_cost_final_is_checked_at_construction():
    drone = dict(system="quadrotor2d", terminate=True, failure_region="near")
    with pytest.raises(ValueError, match="needs training_cost > 0"):
        SACConfig(**drone, training_cost_final=30.0)
    with pytest.raises(ValueError, match=r"training_cost_final must lie in \(0, 300\]"):
        SACConfig(**drone, training_cost=300.0, training_cost_final=600.0)
    with pytest.raises(ValueError, match="training_cost_final must lie in"):
        SACConfig(**drone, training_cost=300.0, training_cost_final=0.0)
    with pytest.raises(ValueError, match="use n_steps=1"):
        SACConfig(**drone, training_cost=300.0, training_cost_final=30.0, n_steps=3)
    for bad in ((0.5, 0.5), (0.2, 1.5), (0.2,), (-0.1, 0.5)):
        with pytest.raises(ValueError, match=r"training_cost_anneal must be two fractions"):
            SACConfig(**drone, training_cost=300.0, training_cost_anneal=bad)
    cfg = SACConfig(
        **drone,
        total_steps=10_000,
        training_cost=300.0,
        training_cost_final=30.0,
        training_cost_anneal=[0.2, 0.6],
    )
    costs = [cfg.training_cost_at(t) for t in range(0, 10_001, 500)]
    assert costs[:5] == [300.0] * 5 and costs[12:] == [pytest.approx(30.0)] * 9
    assert all(a > b for a, b in itertools.pairwise(costs[4:13]))  # falls in between
    assert costs[8] == pytest.approx(300.0 * 0.1**0.5)  # geometric: the midpoint is sqrt(c0 c1)
    assert SACConfig(**drone, training_cost=300.0).training_cost_at(10**6) == 300.0


def test_an_annealed_training_cost_relabels_the_samples_and_moves_the_value_prior(tmp_path):
    """The replay buffer holds frames of every cost: each sampled step's reward is recomputed at
    the current cost (at the collection's cost it reproduces the stored reward exactly, failed
    steps included), and the value prior is the LQR of the current cost in the critic and in
    its target."""
    from sdec_trl.baselines import lqr_value_prior, lqr_weights

    trainer = _drone_trainer(
        tmp_path,
        sigma=1.0,
        failure_region="near",
        failure_reward=-300.0,
        training_cost=300.0,
        training_cost_final=30.0,
        training_cost_anneal=(0.5, 0.9),
        value_prior=True,
        warmup_steps=500,
    )
    try:
        trainer.train_round()
        assert trainer._cost == 300.0
        trainer.train()
        stored = trainer.replay_buffer.storage[: len(trainer.replay_buffer)]
        failed = stored.get(("next", "terminated")).squeeze(-1)
        assert failed.any() and not failed.all()
        options = dict(sigma=1.0, terminate=True, failure_reward=-300.0, failure_region="near")
        assert trainer._cost == 30.0
        relabelled = trainer._relabel(stored.clone()).get(("next", "reward")).squeeze(-1)
        assert (relabelled[failed] == -300.0).all()
        system = make_system("quadrotor2d", training_cost=30.0, **options)
        state, action = stored.get("state")[~failed], stored.get("action")[~failed]
        torch.testing.assert_close(relabelled[~failed], system.reward(state, action))
        # the first 500 frames were collected at c = 300: relabelled at 300 they are unchanged
        trainer._cost_system = make_system("quadrotor2d", training_cost=300.0, **options)
        early = stored[:500]
        torch.testing.assert_close(
            trainer._relabel(early.clone()).get(("next", "reward")), early.get(("next", "reward"))
        )
        P = lqr_value_prior(system, **lqr_weights(system)).P
        start = make_system("quadrotor2d", training_cost=300.0, **options)
        assert float(lqr_value_prior(start, **lqr_weights(start)).P.norm()) > 1.5 * float(P.norm())
        for params in (
            trainer.loss.qvalue_network_params,
            trainer.loss.target_qvalue_network_params,
        ):
            torch.testing.assert_close(
                params.get(("module", "value_prior", "P")), P.expand(2, 6, 6)
            )
        costs = read_scalar(trainer.run.path, "train/training_cost")
        assert costs[0][1] == 300.0 and costs[-1][1] == pytest.approx(30.0)
    finally:
        trainer.close()


def test_the_averaged_actor_is_the_polyak_average_evaluated_deployed_and_resumed(tmp_path):
    """actor_average: after each round of n updates the averaged weights move by 1 - (1 -
    tau)^n toward the actor's; the evaluations, the checkpoint's policy and an exact resume
    all carry the average, while the data still come from the actor."""
    from sdec_trl.training.registry import load_run_policy

    with pytest.raises(ValueError, match=r"actor_average must lie in \[0, 1\)"):
        tiny(actor_average=1.0)
    tau = 0.05
    trainer = SACTrainer(tiny(actor_average=tau), tmp_path / "probe", progress=False)
    try:
        assert trainer.policy() is trainer.averaged_actor
        while trainer.num_updates == 0:
            before = [p.clone() for p in trainer.averaged_actor.parameters()]
            start = trainer.num_updates
            trainer.train_round()
        n = trainer.num_updates - start
        weight = 1.0 - (1.0 - tau) ** n
        for old, new, actor in zip(
            before, trainer.averaged_actor.parameters(), trainer.actor.parameters(), strict=True
        ):
            torch.testing.assert_close(new, old + weight * (actor - old))
            assert not torch.equal(new, actor)
    finally:
        trainer.close()

    full = SACTrainer(tiny(actor_average=tau), tmp_path / "full", progress=False)
    full.train()
    SACTrainer(tiny(actor_average=tau, total_steps=400), tmp_path / "half", progress=False).train()
    resumed = SACTrainer(tiny(actor_average=tau), tmp_path / "half", resume=True, progress=False)
    resumed.train()
    a, b = full.averaged_actor.state_dict(), resumed.averaged_actor.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    assert [e["mean"] for e in full.evaluations] == [e["mean"] for e in resumed.evaluations]
    # beside the average, each evaluation scores the actor itself on the same starts
    logged = read_scalar(full.run.path, "eval/actor_return_mean")
    assert [v for _, v in logged] == [e["actor_mean"] for e in full.evaluations]
    assert len(logged) == len(read_scalar(full.run.path, "eval/return_mean"))
    assert logged[-1][1] == full.evaluate(policy=full.actor).mean
    assert logged[-1][1] != full.evaluations[-1]["mean"]  # the average is another policy
    policy = load_run_policy(tmp_path / "full")[0]
    for key, value in policy.state_dict().items():
        torch.testing.assert_close(value, a[key], rtol=0, atol=0, msg=key)


def test_exploring_starts_in_training_only_and_resumed_exactly(tmp_path):
    """start_probability: the training episodes start in the box at that rate and from the
    system's own starts otherwise, and a resumed run repeats the uninterrupted one (the
    transform's generator is in the checkpoint); bad settings fail at construction."""
    for bad, match in (
        (dict(start_probability=0.5), "give both corners"),
        (dict(start_low=(0.0, 0.0), start_high=(1.0, 1.0)), "give start_probability > 0"),
        (
            dict(start_probability=0.5, start_low=(0.0, 2.0), start_high=(1.0, 1.0)),
            "low <= high everywhere",
        ),
        (dict(start_probability=1.5, start_low=(0.0,), start_high=(1.0,)), "start_probability"),
    ):
        with pytest.raises(ValueError, match=match):
            tiny(**bad)
    box = dict(start_probability=0.5, start_low=(2.0, 3.0), start_high=(2.5, 3.5))
    with pytest.raises(ValueError, match="low must be 2 finite numbers"):
        SACTrainer(tiny(start_probability=0.5, start_low=(0.0,), start_high=(1.0,)), tmp_path / "x")
    full = SACTrainer(tiny(**box), tmp_path / "full", progress=False)
    full.train()
    stored = full.replay_buffer.storage[: len(full.replay_buffer)]
    first = stored.get("episode_step").squeeze(-1) == 0
    start = stored.get("state")[first]
    boxed = (start[:, 1] >= 3.0) & (start[:, 1] <= 3.5) & (start[:, 0] >= 2.0)
    # the pendulum's own starts have |theta_dot| <= 1: about half the episodes start in the box
    assert 0.2 < boxed.float().mean().item() < 0.8
    assert (start[~boxed][:, 1].abs() <= 1.0).all()
    SACTrainer(tiny(total_steps=400, **box), tmp_path / "half", progress=False).train()
    resumed = SACTrainer(tiny(**box), tmp_path / "half", resume=True, progress=False)
    resumed.train()
    a, b = full.loss.state_dict(), resumed.loss.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    assert [e["mean"] for e in full.evaluations] == [e["mean"] for e in resumed.evaluations]


def test_goal_action_offset_measures_the_deterministic_action_at_the_goal(tmp_path):
    """eval/goal_action_offset: |pi(x*) - u*| in half-widths of the action box, logged at
    every evaluation; a policy whose mean is zero holds the pendulum's goal (u* = 0) and one
    whose mean is atanh(0.5) pushes it half the box away; None without a target."""
    trainer = SACTrainer(tiny(total_steps=400), tmp_path / "run", progress=False)
    try:
        trainer.train()
        logged = read_scalar(trainer.run.path, "eval/goal_action_offset")
        assert len(logged) == len(trainer.evaluations)
        assert [v for _, v in logged] == [e["goal_action_offset"] for e in trainer.evaluations]
        last = [m for m in trainer.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
            assert trainer.goal_action_offset() == 0.0
            last.bias[0] = math.atanh(0.5)
            assert trainer.goal_action_offset() == pytest.approx(0.5, abs=1e-6)
        trainer.train_system.target_state = None
        assert trainer.goal_action_offset() is None
    finally:
        trainer.close()


def test_symmetry_gives_an_invariant_critic_an_equivariant_actor_and_reloads(tmp_path):
    """symmetry: the trained critic's Q is invariant and the actor equivariant under the
    pendulum's reflection (the goal's action exactly 0), the run reloads (the trainer's
    evaluation to the digit), and bad settings fail at construction."""
    from sdec_trl.training.registry import load_run_policy
    from sdec_trl.training.sac import make_sac_components
    from sdec_trl.transforms import SymmetrizedFeatures

    with pytest.raises(ValueError, match="symmetry averages the spectral critic's features"):
        tiny(symmetry=True, features="mlp")
    unmirrored = make_system("pendulum")
    unmirrored.reflection = None
    with pytest.raises(ValueError, match="symmetry=True needs a system with a reflection; 'pend"):
        make_sac_components(tiny(symmetry=True), unmirrored)
    trainer = SACTrainer(tiny(total_steps=400, symmetry=True), tmp_path / "run", progress=False)
    try:
        trainer.train()
        critic = trainer.loss.qvalue_network.module
        assert isinstance(critic.features, SymmetrizedFeatures)
        mirror = trainer.train_system.reflection
        s = torch.randn(64, 2)
        a = 2 * torch.rand(64, 1) - 1
        params = trainer.loss.qvalue_network_params["module"]
        q = critic.values(s, a, params)
        assert q.shape == (2, 64) and q.std() > 0
        mirrored = critic.values(mirror.state_map(s), mirror.action_map(a), params)
        torch.testing.assert_close(mirrored, q)
        assert trainer.goal_action_offset() < 1e-6
        policy, system, _, _ = load_run_policy(tmp_path / "run")
        again = evaluate_policy(policy, system, num_episodes=4, seed=trainer.config.eval_seed)
        assert again.mean == trainer.evaluations[-1]["mean"]
    finally:
        trainer.close()


def test_actor_horizon_reaches_the_loss_and_is_refused_for_the_mlp_critic(tmp_path):
    """actor_horizon: the config's H is the loss's, a short run trains and resumes with it,
    and H < 1 or the (model-free) MLP critic fail at construction."""
    with pytest.raises(ValueError, match="actor_horizon must be an integer >= 1"):
        tiny(actor_horizon=0)
    with pytest.raises(ValueError, match="model-free baseline"):
        tiny(actor_horizon=3, features="mlp")
    trainer = SACTrainer(tiny(total_steps=400, actor_horizon=3), tmp_path / "run", progress=False)
    try:
        trainer.train()
        assert trainer.loss.actor_horizon == 3
        assert math.isfinite(trainer.evaluations[-1]["mean"])
    finally:
        trainer.close()
    resumed = SACTrainer(tiny(actor_horizon=3), tmp_path / "run", resume=True, progress=False)
    try:
        assert resumed.loss.actor_horizon == 3
    finally:
        resumed.close()
