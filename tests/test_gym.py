"""The gymnasium adapter and its registrations."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sdec_trl  # noqa: F401  (registers the ids)
from sdec_trl.envs import GYM_IDS


# check_env's advice (not failures): unbounded observation boxes are the truth here (velocities
# and noisy positions have no bound), and the pendulum keeps gymnasium's [-2, 2] torque box.
@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is:UserWarning")
@pytest.mark.filterwarnings(
    "ignore:.*we recommend using a symmetric and normalized space:UserWarning"
)
@pytest.mark.parametrize("env_id", sorted(GYM_IDS))
@pytest.mark.parametrize("sigma", [0.0, 1.0])
def test_check_env(env_id, sigma):
    env = gym.make(env_id, sigma=sigma)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.system.name == GYM_IDS[env_id]


@pytest.mark.parametrize("env_id", sorted(GYM_IDS))
def test_episode_truncates_at_horizon_and_same_seed_same_episode(env_id):
    def episode(seed):
        env = gym.make(env_id, sigma=1.0)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for t in range(1000):  # noqa: B007  (t is the episode length)
            obs, _reward, term, trunc, _info = env.step(env.action_space.sample())
            out.append(obs)
            if term or trunc:
                break
        return np.stack(out), t, term, trunc

    a, t, term, trunc = episode(5)
    b, *_ = episode(5)
    np.testing.assert_array_equal(a, b)
    horizon = gym.make(env_id).unwrapped.system.horizon
    assert term or (trunc and t == horizon - 1)


def test_pendulum_adapter_matches_gymnasium_pendulum_v1():
    ref = gym.make("Pendulum-v1").unwrapped
    ours = gym.make("sdec_trl/Pendulum-v0").unwrapped
    obs_ref, _ = ref.reset(seed=7)
    obs, _ = ours.reset(options={"state": ref.state})
    np.testing.assert_allclose(obs, obs_ref, atol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
        obs_ref, r_ref, *_ = ref.step(a)
        obs, r, *_ = ours.step(a)
        np.testing.assert_allclose(obs, obs_ref, atol=1e-5)
        # gymnasium squares the float32 torque in float32 (NumPy 2 promotion): float32 precision
        assert r == pytest.approx(r_ref, rel=1e-6, abs=1e-7)


def test_cartpole_adapter_terminates_with_minus_1000():
    env = gym.make("sdec_trl/CartPoleSwingUp-v0").unwrapped
    env.reset(seed=0, options={"state": [2.39, 1.0, 0.5, 0.0]})
    _, reward, term, trunc, _ = env.step(np.ones(1, dtype=np.float32))
    assert term and not trunc and reward == -1000.0
