"""The evaluation protocol: returns, masking after termination, determinism."""

import pytest
import torch
from tensordict.nn import TensorDictModule

from sdec_trl import make_system
from sdec_trl.evaluation import EVAL_EPISODES, evaluate_policy


def constant(value, width=1):
    return TensorDictModule(
        lambda obs: torch.full((*obs.shape[:-1], width), value),
        in_keys=["observation"],
        out_keys=["action"],
    )


def test_returns_are_undiscounted_sums_over_the_horizon():
    system = make_system("pendulum", sigma=1.0)
    policy = TensorDictModule(
        lambda obs: -2.0 * obs[..., 1:2] - 0.5 * obs[..., 2:3],
        in_keys=["observation"],
        out_keys=["action"],
    )
    result = evaluate_policy(policy, system, num_episodes=6, seed=3)
    assert result.episode_length == 200
    # the same episodes by hand: same seed, same starts and noise
    from sdec_trl import make_env

    env = make_env(system, num_envs=6, seed=3)
    td = env.reset()
    total = torch.zeros(6, dtype=torch.float64)
    for _ in range(200):
        td = env.step(policy(td))
        total += td["next", "reward"][:, 0].double()
        td = td["next"].clone()
    torch.testing.assert_close(torch.tensor(result.returns, dtype=torch.float64), total)
    assert result.mean == pytest.approx(sum(result.returns) / 6)
    assert result.std == pytest.approx(
        torch.tensor(result.returns, dtype=torch.float64).std(unbiased=False).item()
    )


def test_default_protocol_is_50_fixed_episodes_and_deterministic():
    system = make_system("pendulum", sigma=1.0)
    a = evaluate_policy(constant(0.0), system)
    b = evaluate_policy(constant(0.0), system)
    assert a.num_episodes == EVAL_EPISODES == 50
    assert a.returns == b.returns
    assert a.std > 0  # different starts and noise across episodes


def test_return_stops_at_the_first_done():
    system = make_system("cartpole")
    result = evaluate_policy(constant(1.0), system, num_episodes=4)
    # pushing right always leaves the track before the horizon: -1000 once, nothing after
    assert result.episode_length < 200
    assert all(-1000 - 200 * torch.pi**2 < r < -1000 for r in result.returns)


def test_training_evaluations_use_the_protocol_starts_unless_told_otherwise(tmp_path):
    from sdec_trl.evaluation import EVAL_SEED, evaluate_policy
    from sdec_trl.training import SACConfig, SACTrainer

    kw = dict(num_envs=4, warmup_steps=100, total_steps=200, eval_episodes=5, num_features=16,
              batch_size=16, actor_hidden=(16, 16), threads=1, compile=False)  # fmt: skip
    protocol = SACTrainer(SACConfig(**kw), tmp_path / "a", progress=False)
    assert protocol.config.eval_seed == EVAL_SEED
    reference = evaluate_policy(protocol.policy(), protocol.eval_system, num_episodes=5)
    assert protocol.evaluate().returns == reference.returns  # the protocol's starts and noise
    other = SACTrainer(SACConfig(eval_seed=7, **kw), tmp_path / "b", progress=False)
    assert other.evaluate().returns != reference.returns  # validation starts: other episodes
    protocol.close()
    other.close()
