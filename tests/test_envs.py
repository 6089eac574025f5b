"""The batched TorchRL environment: shapes, seeding, truncation, termination, TorchRL interop."""

import math

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import RewardScaling, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from sdec_trl import ControlEnv, make_env, make_system

from .conftest import SYSTEM_NAMES, devices


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_check_env_specs(name):
    check_env_specs(make_env(name, num_envs=5, sigma=1.0, seed=0))


@pytest.mark.parametrize("name", SYSTEM_NAMES)
@pytest.mark.parametrize("device", devices())
def test_batch_shapes_and_device(name, device):
    env = make_env(name, num_envs=7, sigma=1.0, seed=0, device=device)
    s = env.system
    roll = env.rollout(5, break_when_any_done=False)
    assert roll.batch_size == (7, 5)
    assert roll["state"].shape == (7, 5, s.state_dim)
    assert roll["observation"].shape == (7, 5, s.obs_dim)
    assert roll["action"].shape == (7, 5, s.action_dim)
    assert roll["next", "reward"].shape == (7, 5, 1)
    for key in ("done", "terminated", "truncated"):
        assert roll["next", key].shape == (7, 5, 1) and roll["next", key].dtype == torch.bool
    assert roll["state"].device.type == torch.device(device).type
    torch.testing.assert_close(roll["observation"], s.observe(roll["state"]))


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_same_seed_same_rollout_and_different_seed_differs(name):
    def run(seed):
        env = make_env(name, num_envs=4, sigma=1.0, seed=seed)
        torch.manual_seed(0)  # the random policy draws from the global generator
        return env.rollout(30, break_when_any_done=False)

    a, b, c = run(11), run(11), run(12)
    torch.testing.assert_close(a["next", "state"], b["next", "state"], rtol=0, atol=0)
    assert not torch.allclose(a["state"][:, 0], c["state"][:, 0])


def test_set_seed_restarts_the_stream():
    env = make_env("pendulum", num_envs=3, sigma=1.0, seed=0)
    first = env.reset()["state"].clone()
    env.reset()
    env.set_seed(0)
    torch.testing.assert_close(env.reset()["state"], first)


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_truncation_at_horizon(name):
    env = make_env(name, num_envs=3, sigma=0.0, seed=0)
    system = env.system
    td = env.reset()
    # hold the target action where there is one: no failure before the horizon
    td["action"] = system.target_action.float().expand(3, -1).clone()
    for t in range(system.horizon):
        td = env.step(td)
        nxt = td["next"]
        if name == "cartpole":
            assert not nxt["terminated"].any()
        assert nxt["truncated"].all().item() == (t == system.horizon - 1)
        assert (nxt["done"] == (nxt["truncated"] | nxt["terminated"])).all()
        assert (nxt["episode_step"] == t + 1).all()
        td = nxt.clone().set("action", td["action"])
    # an auto-resetting rollout restarts the counter after the horizon
    roll = env.rollout(system.horizon + 2, break_when_any_done=False)
    assert (roll["episode_step"][:, system.horizon] == 0).all()


def test_cartpole_leaving_track_terminates_with_minus_1000():
    env = make_env("cartpole", num_envs=2, sigma=0.0, seed=0)
    td = env.reset(
        env.reset().set("state", torch.tensor([[2.39, 1.0, 0.5, 0.0], [0.0, 0.0, 0.5, 0.0]])),
        set_state=True,
    )
    td["action"] = torch.ones(2, 1)
    nxt = env.step(td)["next"]
    assert nxt["terminated"][:, 0].tolist() == [True, False]
    assert nxt["done"][:, 0].tolist() == [True, False]
    assert nxt["truncated"][:, 0].tolist() == [False, False]
    assert nxt["reward"][0, 0].item() == -1000.0
    expected = -(((0.5 % (2 * math.pi)) - math.pi) ** 2)
    assert nxt["reward"][1, 0].item() == pytest.approx(expected, rel=1e-6)


def test_partial_reset_only_resets_done_envs():
    env = make_env("cartpole", num_envs=2, sigma=0.0, seed=0)
    td = env.reset(
        env.reset().set("state", torch.tensor([[2.39, 1.0, 0.5, 0.0], [0.0, 0.0, 0.5, 0.0]])),
        set_state=True,
    )
    td["action"] = torch.ones(2, 1)
    _, nxt = env.step_and_maybe_reset(td)
    assert nxt["episode_step"][:, 0].tolist() == [0, 1]
    assert nxt["state"][0, 0].abs() <= 0.05  # freshly sampled start
    torch.testing.assert_close(
        nxt["state"][1], env.system.dynamics(td["state"][1:], td["action"][1:])[0]
    )


def test_reset_set_state_checks_shape():
    env = make_env("pendulum", num_envs=2)
    td = env.reset()
    td = td.exclude("state").set("state", torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"'state' of shape \(2, 3\); expected \(2, 2\)"):
        env.reset(td, set_state=True)
    td = env.reset().set("state", torch.tensor([[0.0, 1.0], [float("inf"), 0.0]]))
    with pytest.raises(
        ValueError, match=r"reset state of system 'pendulum' is not finite at env indices \[1\]"
    ):
        env.reset(td, set_state=True)


def test_make_env_errors():
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
        make_env("pendulum", num_envs=0)
    with pytest.raises(ValueError, match="unknown system"):
        make_env("pendulumm")
    with pytest.raises(ValueError, match="apply to built-in system names only"):
        make_env(make_system("pendulum"), sigma=1.0)
    with pytest.raises(ValueError, match=r"system must be a sdec_trl\.ControlSystem"):
        ControlEnv("pendulum")
    with pytest.raises(ValueError, match="dtype must be"):
        make_env("pendulum", dtype=torch.float16)


def test_collector_transformed_env_and_reward_scaling():
    base = make_env("pendulum", num_envs=8, sigma=1.0, seed=0)
    env = TransformedEnv(base, RewardScaling(loc=0.0, scale=0.5))
    policy = TensorDictModule(
        lambda obs: -obs[..., 1:2] * 2.0, in_keys=["observation"], out_keys=["action"]
    )
    collector = Collector(
        env,
        policy,
        frames_per_batch=8 * 25,
        total_frames=8 * 50,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[0]
    assert batch.batch_size == (8, 25)
    raw = base.system.reward(batch["state"], batch["action"])
    torch.testing.assert_close(batch["next", "reward"][..., 0], 0.5 * raw)
    # frames are consecutive in time: the next state of t is the state of t+1
    torch.testing.assert_close(batch["next", "state"][:, :-1], batch["state"][:, 1:])


def test_standard_episode_steper_composes():
    env = TransformedEnv(make_env("pendulum", num_envs=2, seed=0), StepCounter(max_steps=10))
    roll = env.rollout(50)
    assert roll.shape == (2, 10)


def test_exploring_starts_draw_the_box_share_of_resets_and_leave_running_envs():
    """ExploringStarts: a reset draws from the box with the given probability (binomial
    error), uniformly within it (each coordinate's mean and spread), with the observation
    recomputed; a partial reset leaves the envs that are not reset as they are; the base env
    alone keeps the system's own starts."""
    from sdec_trl.envs import ExploringStarts

    n, p = 4000, 0.3
    low, high = [-1.0, -0.5, math.pi - 0.2, -2.0], [1.0, 0.5, math.pi + 0.2, 2.0]
    base = make_env("cartpole", num_envs=n, seed=0)
    env = TransformedEnv(base, ExploringStarts(base.system, low, high, p, seed=1))
    td = env.reset()
    state = td["state"]
    torch.testing.assert_close(td["observation"], base.system.observe(state))
    # the system's own starts have theta in [0, pi] and |pos| <= 0.05: the box's are apart
    boxed = state[:, 0].abs() > 0.05
    assert abs(boxed.float().mean().item() - p * 0.95) < 4 * math.sqrt(p * (1 - p) / n)
    in_box = (state >= torch.tensor(low)) & (state <= torch.tensor(high))
    assert in_box[boxed].all()
    drawn = state[boxed].double()
    width = torch.tensor(high, dtype=torch.float64) - torch.tensor(low, dtype=torch.float64)
    middle = (torch.tensor(high, dtype=torch.float64) + torch.tensor(low, dtype=torch.float64)) / 2
    # the box's theta is partly in [0, pi]: check the uniform law on the other coordinates
    k = drawn.shape[0]
    se = width / math.sqrt(12 * k)
    assert ((drawn.mean(0) - middle).abs()[[1, 3]] < 4 * se[[1, 3]]).all()
    torch.testing.assert_close(
        drawn.std(0)[[1, 3]], (width / math.sqrt(12))[[1, 3]], rtol=0.08, atol=0
    )
    # a partial reset: envs not reset keep their state
    nxt = env.rand_step(td)["next"].clone()
    mask = torch.zeros(n, 1, dtype=torch.bool)
    mask[::2] = True
    nxt["_reset"] = mask
    out = env.reset(nxt.clone(), set_state=False)
    torch.testing.assert_close(out["state"][1::2], nxt["state"][1::2])
    assert not torch.equal(out["state"][::2], nxt["state"][::2])
    # the base env without the transform: the cart-pole's own starts only
    own = base.reset()["state"]
    assert (own[:, 0].abs() <= 0.05).all() and ((own[:, 2] >= 0) & (own[:, 2] <= math.pi)).all()
    # probability 1: every reset from the box
    every = TransformedEnv(base, ExploringStarts(base.system, low, high, 1.0, seed=2))
    s = every.reset()["state"]
    assert ((s >= torch.tensor(low)) & (s <= torch.tensor(high))).all()


def test_exploring_starts_errors():
    from sdec_trl.envs import ExploringStarts

    system = make_system("cartpole")
    box = ([0.0] * 4, [1.0] * 4)
    with pytest.raises(ValueError, match=r"probability must lie in \(0, 1\]"):
        ExploringStarts(system, *box, 0.0)
    with pytest.raises(ValueError, match="low must be 4 finite numbers"):
        ExploringStarts(system, [0.0] * 3, [1.0] * 4, 0.5)
    with pytest.raises(ValueError, match="high must be 4 finite numbers"):
        ExploringStarts(system, [0.0] * 4, [1.0, 1.0, float("nan"), 1.0], 0.5)
    with pytest.raises(ValueError, match="high must be >= low"):
        ExploringStarts(system, [0.0] * 4, [1.0, -1.0, 1.0, 1.0], 0.5)
    with pytest.raises(ValueError, match=r"system must be a sdec_trl\.ControlSystem"):
        ExploringStarts("cartpole", *box, 0.5)
