"""The critic's value prior: the discounted LQR cost-to-go about the goal (modules/value_prior)."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from sdec_trl import ControlSystem, make_system
from sdec_trl.baselines import lqr_value_prior
from sdec_trl.baselines.lqr import linear_quadratic_model
from sdec_trl.modules import SpectralCritic
from sdec_trl.modules.value_prior import QuadraticValuePrior
from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures

DT, GAMMA = 0.1, 0.9


def _f(s, a):
    p, v = s.unbind(-1)
    v = v + DT * a[..., 0]
    return torch.stack([p + DT * v, v], -1)


def _r(s, a):
    return -(s[..., 0] ** 2 + 0.1 * s[..., 1] ** 2 + 0.5 * a[..., 0] ** 2)


def double_integrator():
    return ControlSystem(
        name="di", state_dim=2, action_dim=1, dynamics=_f, reward=_r,
        sample_initial_state=lambda n, g: torch.zeros(n, 2), action_low=[-100.0],
        action_high=[100.0], noise_std=[0.0, 0.0], horizon=10, dt=DT, gamma=GAMMA,
        target_state=[0.0, 0.0], target_action=[0.0],
    )  # fmt: skip


def test_lqr_value_prior_solves_the_discounted_bellman_equation():
    """On a linear-quadratic system ``V_0(x) = max_u r(x, u) + gamma V_0(A x + B u)`` at every
    state (the maximum over a fine action grid, so the test does not reuse the gain's formula);
    the undiscounted cost-to-go does not."""
    system = double_integrator()
    prior = lqr_value_prior(system)
    x = torch.randn(64, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    u = torch.linspace(-5.0, 5.0, 20001, dtype=torch.float64)
    xs, us = x.repeat_interleave(len(u), 0), u.repeat(len(x)).unsqueeze(-1)
    backup = (system.reward(xs, us) + GAMMA * prior(system.dynamics(xs, us))).reshape(len(x), -1)
    best = backup.max(1).values
    torch.testing.assert_close(best, prior(x), rtol=1e-6, atol=1e-6)
    undiscounted = QuadraticValuePrior(system, linear_quadratic_model(system).P, torch.zeros(2))
    backup = (system.reward(xs, us) + GAMMA * undiscounted(system.dynamics(xs, us))).reshape(
        len(x), -1
    )
    assert (backup.max(1).values - undiscounted(x)).abs().max() > 1e-2


def test_the_prior_wraps_angles_and_vanishes_at_the_goal():
    system = make_system("pendulum")
    prior = lqr_value_prior(system)
    goal = system.target_state.unsqueeze(0)
    assert float(prior(goal)) == 0.0
    assert float(prior(goal + torch.tensor([[2 * math.pi, 0.0]]))) == pytest.approx(0.0, abs=1e-4)
    assert float(prior(goal + torch.tensor([[0.1, 0.0]]))) < 0.0


@pytest.mark.parametrize(
    "kind, normalize, heads",
    [("rff", True, 1), ("rff", False, 1), ("rff", True, 2), ("nystrom", True, 1)],
    ids=["rff-fused", "rff", "independent-heads", "nystrom"],
)
def test_critic_with_a_prior_adds_gamma_c_v0_of_the_next_state(kind, normalize, heads):
    """Q with the prior = Q without it + gamma c V_0(f(s, a)) on the same heads, through
    forward, the ensemble values (fused or not) and embed's known part; the action gradient
    carries the prior's."""
    system = make_system("pendulum", sigma=1.0)
    if kind == "rff":
        features = RandomFourierFeatures(system, 64, seed=0)
    else:
        features = NystromFeatures(system, 32, num_landmarks=64, seed=0)
    kwargs = {"normalize": normalize, "scale": 3.0, "reward_scale": 2.0, "heads": heads}
    prior = lqr_value_prior(system)
    plain = SpectralCritic(features, **kwargs)
    with_prior = SpectralCritic(features, value_prior=prior, **kwargs)
    with_prior.load_state_dict(plain.state_dict(), strict=False)
    g = torch.Generator().manual_seed(1)
    s = torch.randn(7, 2, generator=g)
    a = torch.rand(7, 1, generator=g, requires_grad=True)
    extra = system.gamma * 2.0 * prior(system.dynamics(s, a))
    torch.testing.assert_close(with_prior(s, a)[:, 0], plain(s, a)[:, 0] + extra)
    stacked = TensorDict.from_module(plain).expand(max(heads, 3) if heads == 1 else heads).clone()
    torch.testing.assert_close(
        with_prior.values(s, a, stacked), plain.values(s, a, stacked) + extra, rtol=1e-5, atol=1e-5
    )
    assert with_prior.fused == plain.fused == (kind == "rff" and normalize and heads == 1)
    known_prior, known_plain = with_prior.embed(s, a)[1], plain.embed(s, a)[1]
    torch.testing.assert_close(known_prior, known_plain + extra)
    (grad_prior,) = torch.autograd.grad(with_prior(s, a).sum(), a)
    (grad_plain,) = torch.autograd.grad(plain(s, a).sum(), a)
    (grad_extra,) = torch.autograd.grad(extra.sum(), a)
    torch.testing.assert_close(grad_prior, grad_plain + grad_extra)


def test_the_floor_keeps_the_quadratic_inside_its_level_set_and_is_flat_beyond():
    system = make_system("pendulum")
    plain, floored = lqr_value_prior(system), lqr_value_prior(system, floor=-1.0)
    x = torch.tensor([[0.1, 0.2], [0.3, -0.5], [2.0, 0.0], [0.0, 8.0]])
    v = plain(x)
    assert (v[:2] > -1.0).all() and (v[2:] < -1.0).all()
    torch.testing.assert_close(floored(x), torch.cat([v[:2], torch.full((2,), -1.0)]))


def test_bad_priors_are_refused():
    system = make_system("pendulum")
    with pytest.raises(ValueError, match=r"P must have shape \(2, 2\)"):
        QuadraticValuePrior(system, torch.eye(3), torch.zeros(2))
    with pytest.raises(ValueError, match="symmetric"):
        QuadraticValuePrior(system, torch.tensor([[1.0, 1.0], [0.0, 1.0]]), torch.zeros(2))
    with pytest.raises(ValueError, match="positive semi-definite"):
        QuadraticValuePrior(system, -torch.eye(2), torch.zeros(2))
    with pytest.raises(ValueError, match="target_state must have 2 entries"):
        QuadraticValuePrior(system, torch.eye(2), torch.zeros(3))
    with pytest.raises(ValueError, match=r"value_prior must be an nn\.Module"):
        SpectralCritic(RandomFourierFeatures(system, 8, seed=0), value_prior=lambda x: x)
    with pytest.raises(ValueError, match="gamma"):
        lqr_value_prior(system, gamma=1.5)
    with pytest.raises(ValueError, match="floor must be a finite negative value"):
        lqr_value_prior(system, floor=0.5)


def test_config_and_trainer_refuse_a_prior_they_cannot_build(tmp_path):
    from sdec_trl.training import SACConfig, SACTrainer

    with pytest.raises(ValueError, match="value_prior adds a known value"):
        SACConfig(features="mlp", value_prior=True)
    with pytest.raises(ValueError, match="needs value_prior=True"):
        SACConfig(value_prior_floor=-1.0)
    with pytest.raises(ValueError, match="value_prior_floor"):
        SACConfig(value_prior=True, value_prior_floor=0.0)
    no_goal = ControlSystem(
        name="no_goal", state_dim=2, action_dim=1, dynamics=_f, reward=_r,
        sample_initial_state=lambda n, g: torch.zeros(n, 2), action_low=[-1.0],
        action_high=[1.0], noise_std=[0.0, 0.1], horizon=10, dt=DT,
    )  # fmt: skip
    config = SACConfig(system="no_goal", value_prior=True, total_steps=2000, num_features=16)
    with pytest.raises(ValueError, match="value_prior"):
        SACTrainer(config, tmp_path, system=no_goal, progress=False)


def test_a_compiled_run_with_the_prior_trains_without_graph_breaks(tmp_path):
    """The prior's state error (its angle mask) inside the compiled update: no dynamo warning
    (warnings are errors here), finite losses, and the prior in the checkpoint's critic."""
    from sdec_trl.training import SACConfig, SACTrainer

    config = SACConfig(
        system="pendulum", sigma=1.0, total_steps=600, warmup_steps=200, num_envs=4,
        steps_per_round=25, eval_every=600, eval_episodes=2, num_features=32,
        actor_hidden=(32, 32), batch_size=32, threads=1, compile=True, value_prior=True,
    )  # fmt: skip
    trainer = SACTrainer(config, tmp_path / "run", progress=False)
    summary = trainer.train()
    assert math.isfinite(summary["final_return_mean"])
    critic = trainer.loss.qvalue_network.module
    torch.testing.assert_close(critic.value_prior.P, lqr_value_prior(make_system("pendulum")).P)


def test_with_the_prior_the_first_critic_is_the_priors_q():
    """The residual heads start at zero (and their targets): Q = c r + gamma c V_0(f(s, a))."""
    from sdec_trl.training import SACConfig
    from sdec_trl.training.sac import make_sac_components

    system = make_system("pendulum", sigma=1.0)
    config = SACConfig(system="pendulum", value_prior=True, reward_scale=2.0, num_features=32)
    loss = make_sac_components(config, system)["loss"]
    SoftUpdate(loss, tau=0.005)  # a target updater, as in training
    critic = loss.qvalue_network.module
    s, a = torch.randn(6, 2), torch.rand(6, 1)
    expected = 2.0 * system.reward(s, a) + system.gamma * 2.0 * lqr_value_prior(system)(
        system.dynamics(s, a)
    )
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        q = critic.values(s, a, params["module"])
        torch.testing.assert_close(q, expected.expand_as(q))
