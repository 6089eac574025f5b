"""SDEC-SAC's loss: the same numbers as TorchRL's SACLoss, a hand computation, the gradients."""

import copy
import math

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.objectives import SACLoss, SoftUpdate

from sdec_trl import make_env
from sdec_trl.baselines import lqr_value_prior
from sdec_trl.losses import SpectralSACLoss, centred_ridge_fit
from sdec_trl.modules import (
    MLPCritic,
    SpectralCritic,
    TanhNormalPolicy,
    make_actor,
    tanh_normal_rsample,
)
from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures

ENV = make_env("pendulum", num_envs=4, sigma=1.0, seed=0)


def batch(n_steps=8):
    torch.manual_seed(1)
    data = ENV.rollout(n_steps, break_when_any_done=False).reshape(-1)
    data["next", "terminated"][::5] = True  # some terminal transitions
    return data


def spectral_loss(kind="rff", normalize=False, m=32, heads=1, prior=False, **kw):
    system = ENV.system
    if kind == "rff":
        feats = RandomFourierFeatures(system, m, seed=0)
    else:
        feats = NystromFeatures(system, m, num_landmarks=2 * m, seed=0)
    critic = TensorDictModule(
        SpectralCritic(
            feats,
            normalize=normalize,
            scale=3.0 if normalize else 1.0,
            heads=heads,
            value_prior=lqr_value_prior(system) if prior else None,
        ),
        in_keys=["state", "action"],
        out_keys=["state_action_value"],
    )
    torch.manual_seed(2)
    loss = SpectralSACLoss(make_actor(system, hidden=(32, 32)), critic, **kw)
    loss.make_value_estimator(gamma=0.97)
    SoftUpdate(loss, tau=0.01)  # a target updater, as in training
    return loss


def mlp_loss():
    critic = TensorDictModule(
        MLPCritic(3, 1, hidden=(16, 16)),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )
    torch.manual_seed(2)
    loss = SpectralSACLoss(make_actor(ENV.system, hidden=(32, 32)), critic)
    loss.make_value_estimator(gamma=0.97)
    SoftUpdate(loss, tau=0.01)
    return loss


@pytest.mark.parametrize(
    "make",
    [
        lambda: spectral_loss("rff"),
        lambda: spectral_loss("nystrom", normalize=True),
        lambda: spectral_loss("rff", num_qvalue_nets=3),
        lambda: spectral_loss("rff", normalize=True, prior=True),
        mlp_loss,
    ],
)
def test_forward_equals_torchrl_sacloss_forward(make):
    loss = make()
    td = batch()
    torch.manual_seed(5)
    ours = loss(td.clone())
    torch.manual_seed(5)
    ref = SACLoss.forward(loss, td.clone())
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
        torch.testing.assert_close(ours[key], ref[key], rtol=1e-5, atol=1e-5, msg=key)


def test_losses_match_a_hand_computation_on_a_tiny_batch():
    system = ENV.system
    feats = RandomFourierFeatures(system, 4, seed=3)
    critic_module = SpectralCritic(feats)
    critic = TensorDictModule(
        critic_module, in_keys=["state", "action"], out_keys=["state_action_value"]
    )
    torch.manual_seed(0)
    actor = make_actor(system, hidden=(8,))
    loss = SpectralSACLoss(actor, critic, num_qvalue_nets=2, alpha_init=0.3)
    loss.make_value_estimator(gamma=0.9)
    SoftUpdate(loss, tau=0.01)
    td = batch()[:3]
    td["next", "terminated"][:] = torch.tensor([[False], [True], [False]])
    torch.manual_seed(7)
    out = loss(td.clone())

    # by hand: heads w_j, b_j; features psi(obs(f(s, a))); Q_j = r(s, a) + gamma_c (w_j psi + b_j)
    heads = loss.qvalue_network_params["module", "head"]
    targets = loss.target_qvalue_network_params["module", "head"]
    gc = system.gamma

    def q(params, s, a, j):
        psi = feats.feature_map(system.observe(system.dynamics(s, a)))
        return system.reward(s, a) + gc * (psi @ params["weight"][j, 0] + params["bias"][j, 0])

    def pi(obs, eps):
        loc, scale = actor.module[0].module(obs)
        u = loc + scale * eps
        a = 2.0 * torch.tanh(u)
        logp = torch.distributions.Normal(loc, scale).log_prob(u) - torch.log(
            2.0 * (1 - torch.tanh(u) ** 2)
        )
        return a, logp.sum(-1)

    torch.manual_seed(7)
    eps_next = torch.randn(3, 1)
    eps = torch.randn(3, 1)
    alpha = 0.3
    s, a, r = td["state"], td["action"], td["next", "reward"][:, 0]
    s2, o, o2 = td["next", "state"], td["observation"], td["next", "observation"]
    a2, logp2 = pi(o2, eps_next)
    v2 = torch.minimum(q(targets, s2, a2, 0), q(targets, s2, a2, 1)) - alpha * logp2
    y = r + 0.9 * torch.tensor([1.0, 0.0, 1.0]) * v2
    lq = ((q(heads, s, a, 0) - y) ** 2).mean() + ((q(heads, s, a, 1) - y) ** 2).mean()
    a1, logp1 = pi(o, eps)
    la = (alpha * logp1 - torch.minimum(q(heads, s, a1, 0), q(heads, s, a1, 1))).mean()
    lalpha = (-math.log(alpha) * (logp1 + (-1.0))).mean()  # target entropy -action_dim = -1
    torch.testing.assert_close(out["loss_qvalue"], lq.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["loss_actor"], la.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["loss_alpha"], lalpha.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["entropy"], -logp1.mean().detach(), rtol=1e-5, atol=1e-5)


def test_each_loss_moves_only_its_own_parameters():
    loss = spectral_loss()
    out = loss(batch())
    actor = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic = [p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    for name, owners in (
        ("loss_actor", actor),
        ("loss_qvalue", critic),
        ("loss_alpha", [loss.log_alpha]),
    ):
        everything = actor + critic + [loss.log_alpha]
        grads = torch.autograd.grad(out[name], everything, retain_graph=True, allow_unused=True)
        for p, g in zip(everything, grads):
            moved = g is not None and bool(g.abs().sum() > 0)
            assert moved == any(p is o for o in owners), name


def test_ensemble_heads_equal_single_head_evaluations():
    for loss in (spectral_loss(normalize=True, kind="nystrom"), mlp_loss()):
        td = batch()
        module = loss.qvalue_network.module
        in_key = loss.qvalue_network.in_keys[0]
        params = loss.qvalue_network_params["module"]
        joint = module.ensemble_forward(td[in_key], td["action"], params)
        for j in range(joint.shape[0]):
            with params[j].to_module(module):
                torch.testing.assert_close(joint[j], module(td[in_key], td["action"]))


def test_heads_are_initialised_differently():
    loss = spectral_loss()
    w = loss.qvalue_network_params["module", "head", "weight"]
    assert not torch.allclose(w[0], w[1])


@pytest.mark.parametrize("system_name", ["pendulum", "quadrotor2d"])
def test_tanh_normal_policy_writes_exactly_what_the_actor_writes(system_name):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = make_env(system_name, num_envs=64, sigma=1.0, seed=0)
    torch.manual_seed(0)
    actor = make_actor(env.system, hidden=(16, 16))
    with torch.no_grad():  # large means: many actions saturate, where TorchRL clamps tanh
        actor.module[0].module[0][-1].weight.mul_(300.0)
    policy = TanhNormalPolicy(actor)
    td = env.reset()
    saturated = 0
    for kind in (None, ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        with set_exploration_type(kind):
            torch.manual_seed(3)
            ref = actor(td.clone())
            torch.manual_seed(3)
            out = policy(td.clone())
        for key in ("loc", "scale", "action"):
            assert torch.equal(out[key], ref[key]), (kind, key)
        low, high = env.system.action_low, env.system.action_high
        assert bool(((out["action"] > low) & (out["action"] < high)).all())  # clamped inside
        saturated += int((ref["loc"].abs() > 7.5).sum())
    assert saturated > 0  # the clamp was exercised
    # the policy runs the actor's own parameters: a change of the actor reaches it
    with torch.no_grad():
        actor.module[0].module[0][-1].bias.add_(0.5)
        ref = actor(td.clone())
    assert torch.equal(policy(td.clone())["action"], ref["action"])
    with set_exploration_type(ExplorationType.MODE), pytest.raises(RuntimeError, match="MODE"):
        policy(td.clone())


def test_a_collector_with_the_tanh_normal_policy_collects_what_the_actor_collects():
    from torchrl.collectors import Collector

    def collect(make_policy):
        env = make_env("pendulum", num_envs=8, sigma=1.0, seed=5)
        torch.manual_seed(0)
        actor = make_actor(env.system, hidden=(16, 16))
        collector = Collector(
            env, make_policy(actor), frames_per_batch=400, total_frames=-1,
            init_random_frames=400, device="cpu", auto_register_policy_transforms=False,
        )  # fmt: skip
        torch.manual_seed(1)
        batches = iter(collector)
        data = [next(batches) for _ in range(2)]
        collector.shutdown()
        return data

    ref, out = collect(lambda actor: actor), collect(TanhNormalPolicy)
    for a, b in zip(ref, out):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(True, True):
            assert torch.equal(a[key], b[key]), key


def test_tanh_normal_policy_refuses_other_actors():
    net = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match="ProbabilisticActor"):
        TanhNormalPolicy(net)
    # a log-probability output is not what the collector's actor writes
    from torchrl.modules import ProbabilisticActor, TanhNormal

    actor = make_actor(ENV.system, hidden=(8,))
    with_log_prob = ProbabilisticActor(
        actor.module[0], in_keys=["loc", "scale"], out_keys=["action"],
        distribution_class=TanhNormal, return_log_prob=True,
    )  # fmt: skip
    assert len(with_log_prob.out_keys) == 4
    with pytest.raises(ValueError, match="loc, scale, action"):
        TanhNormalPolicy(with_log_prob)


def test_tanh_normal_rsample_matches_torchrl_tanhnormal():
    from torchrl.modules import TanhNormal

    loc, scale = torch.randn(50, 2), torch.rand(50, 2) + 0.05
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 1.0])
    torch.manual_seed(0)
    dist = TanhNormal(loc, scale, low=low, high=high)
    ref = dist.rsample()
    torch.manual_seed(0)
    action, log_prob = tanh_normal_rsample(loc, scale, low, high, torch.randn(50, 2))
    torch.testing.assert_close(action, ref)
    # TorchRL recovers u = atanh(a) from the action, which loses digits where tanh saturates;
    # away from saturation the two agree, and everywhere ours equals the closed form in u
    unsaturated = (torch.tanh(loc + scale * _noise(0, (50, 2))).abs() < 0.999).all(-1)
    torch.testing.assert_close(
        log_prob[unsaturated], dist.log_prob(ref)[unsaturated], rtol=1e-4, atol=1e-4
    )
    u = (loc + scale * _noise(0, (50, 2))).double()
    normal = torch.distributions.Normal(loc.double(), scale.double())
    exact = (
        normal.log_prob(u) - torch.log(0.5 * (high - low).double() * (1 - torch.tanh(u) ** 2))
    ).sum(-1)
    torch.testing.assert_close(log_prob.double(), exact, rtol=1e-5, atol=1e-5)


def _noise(seed, shape):
    torch.manual_seed(seed)
    return torch.randn(shape)


def test_keys_are_configurable_with_set_keys():
    loss = spectral_loss()
    td = batch()
    torch.manual_seed(0)
    expected = loss(td.clone())
    td.rename_key_(("next", "reward"), ("next", "r"))
    loss.set_keys(reward="r")
    torch.manual_seed(0)
    got = loss(td)
    torch.testing.assert_close(got["loss_qvalue"], expected["loss_qvalue"])


def test_bad_input():
    actor = make_actor(ENV.system)
    mlp = TensorDictModule(
        torch.nn.Linear(4, 1), in_keys=["observation"], out_keys=["state_action_value"]
    )
    with pytest.raises(
        ValueError, match="must be a TensorDictModule wrapping a SpectralCritic or an MLPCritic"
    ):
        SpectralSACLoss(actor, mlp)
    critic = TensorDictModule(
        SpectralCritic(RandomFourierFeatures(ENV.system, 8, seed=0)),
        in_keys=["state", "action"],
        out_keys=["state_action_value"],
    )
    with pytest.raises(ValueError, match="loss_function must be"):
        SpectralSACLoss(actor, critic, loss_function="huber")
    with pytest.raises(ValueError, match="num_qvalue_nets must be an integer >= 1"):
        SpectralSACLoss(actor, critic, num_qvalue_nets=0)
    with pytest.raises(ValueError, match="features must be a SpectralFeatures"):
        SpectralCritic(torch.nn.Linear(3, 3))


@pytest.mark.parametrize("normalize", [False, True])
def test_critic_ridge_adds_lambda_times_the_heads_squared_weights(normalize):
    # L_Q(lambda) = L_Q(0) + lambda sum_j |w_j g c|^2 (w_j the head, g the LayerNorm gain, c
    # the feature scale), with the same draws; the gradient in w_j differs by
    # 2 lambda w_j g^2 c^2 and nothing else (the actor's and temperature's losses are the same)
    lam = 0.37
    plain, ridge = (
        spectral_loss(normalize=normalize),
        spectral_loss(normalize=normalize, critic_ridge=lam),
    )
    ridge.load_state_dict(plain.state_dict())
    params = plain.qvalue_network_params["module"]
    torch.nn.init.normal_(params["head", "weight"])  # away from the initial zeros
    ridge.qvalue_network_params["module", "head", "weight"].data.copy_(params["head", "weight"])
    if normalize:
        for p in (params, ridge.qvalue_network_params["module"]):
            p["gain"].data.copy_(torch.linspace(0.5, 2.0, p["gain"].shape[-1]))
    data = batch()
    out = {}
    for name, loss in (("plain", plain), ("ridge", ridge)):
        torch.manual_seed(5)
        out[name] = loss(data.clone())
    w = params["head", "weight"][:, 0].detach()
    g = params["gain"].detach() if normalize else 1.0
    c = 3.0 if normalize else 1.0
    expected = lam * (w * g * c).pow(2).sum()
    torch.testing.assert_close(out["ridge"]["loss_qvalue"] - out["plain"]["loss_qvalue"], expected)
    for key in ("loss_actor", "loss_alpha"):
        torch.testing.assert_close(out["ridge"][key], out["plain"][key])
    grads = {}
    for name, loss in (("plain", plain), ("ridge", ridge)):
        weight = loss.qvalue_network_params["module", "head", "weight"]
        (grads[name],) = torch.autograd.grad(out[name]["loss_qvalue"], weight)
    torch.testing.assert_close((grads["ridge"] - grads["plain"])[:, 0], 2 * lam * w * (g * c) ** 2)


def test_critic_ridge_is_refused_for_the_mlp_critic_and_when_negative():
    critic = TensorDictModule(
        MLPCritic(3, 1, hidden=(16, 16)), in_keys=["observation", "action"], out_keys=["q"]
    )
    with pytest.raises(ValueError, match="critic_ridge > 0 needs a SpectralCritic"):
        SpectralSACLoss(make_actor(ENV.system), critic, critic_ridge=1.0)
    with pytest.raises(ValueError, match="critic_ridge"):
        spectral_loss(critic_ridge=-1.0)
    from sdec_trl.training import SACConfig

    with pytest.raises(ValueError, match="the MLP critic has none"):
        SACConfig(features="mlp", critic_ridge=1e-3)
    with pytest.raises(ValueError, match="critic_ridge"):
        SACConfig(critic_ridge=-1e-3)


def test_deepcopy_trains_its_own_parameters():
    loss = spectral_loss("rff")
    twin = copy.deepcopy(loss)
    data = batch()
    torch.manual_seed(5)
    expected = loss(data)["loss_actor"]
    torch.manual_seed(5)
    out = twin(data)
    torch.testing.assert_close(out["loss_actor"], expected)
    out["loss_actor"].backward()
    grads = [p.grad for p in twin.actor_network_params.values(True, True)]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))


def test_independent_heads_read_their_own_feature_block():
    system = ENV.system
    m = 16
    loss = spectral_loss("rff", normalize=True, m=2 * m, heads=2)
    critic = loss.qvalue_network.module
    feats = critic.features
    td = batch()
    params = loss.qvalue_network_params["module"]
    joint = critic.ensemble_forward(td["state"], td["action"], params)  # [2, B, 1]
    # head j is a one-block critic on features j*m .. (j+1)*m of the same draw
    psi, reward = feats.embed(td["state"], td["action"])
    for j in range(2):
        block = torch.nn.functional.layer_norm(psi[:, j * m : (j + 1) * m], (m,))
        w = params["head", "weight"][j, 0] * params["gain"][j] * 3.0
        expected = reward + critic.discount * (block @ w + params["head", "bias"][j])
        torch.testing.assert_close(joint[j, :, 0], expected, rtol=1e-5, atol=1e-5)
    out = loss(td)  # trains: every head's weights get a gradient
    out["loss_qvalue"].backward()
    grad = loss.qvalue_network_params["module", "head", "weight"].grad
    assert grad is not None and bool((grad[:, 0].abs().sum(-1) > 0).all())
    with pytest.raises(ValueError, match="do not split into 3 equal blocks"):
        SpectralCritic(RandomFourierFeatures(system, 32, seed=0), heads=3)
    from sdec_trl.training import SACConfig

    with pytest.raises(ValueError, match="independent_heads needs features='rff'"):
        SACConfig(features="nystrom", independent_heads=True)


def test_td_error_in_keys_and_action_key_are_sacloss_s():
    """The priority is written as SACLoss writes it, the in_keys are SACLoss's (plus the
    critic's input at s'), and the action is read from tensor_keys.action."""
    loss = spectral_loss()
    data = batch()  # one batch (the env's generator moves on between calls)
    td, ref_td = data.clone(), data.clone()
    torch.manual_seed(5)
    loss(td)
    ours = td.get("td_error").clone()
    torch.manual_seed(5)
    SACLoss.forward(loss, ref_td)
    torch.testing.assert_close(ours, ref_td.get("td_error").reshape(ours.shape))
    keys = set(loss.in_keys)
    assert {"action", "observation", "state", ("next", "state"), ("next", "observation")} <= keys
    assert {("next", "reward"), ("next", "terminated")} <= keys
    td = batch()
    torch.manual_seed(0)
    expected = loss(td.clone())["loss_qvalue"]
    td.rename_key_("action", "u")
    loss.set_keys(action="u")
    assert "u" in loss.in_keys
    torch.manual_seed(0)
    torch.testing.assert_close(loss(td)["loss_qvalue"], expected)


def test_target_entropy_of_the_config_moves_only_the_temperature_loss():
    # L_beta = -log(beta) mean(log pi + H): a target lower by 3 adds 3 log(beta) to L_beta, with
    # the same draws, and leaves the actor's and the critic's losses alone
    from sdec_trl.training import SACConfig
    from sdec_trl.training.sac import make_sac_components

    system = ENV.system
    losses = {}
    for target in (None, -4.0):
        config = SACConfig(num_features=32, actor_hidden=(32, 32), target_entropy=target)
        torch.manual_seed(3)
        losses[target] = make_sac_components(config, system)["loss"]
    # the same seeds: the same actor, features and heads
    assert float(losses[None].target_entropy) == -system.action_dim
    assert float(losses[-4.0].target_entropy) == -4.0
    out, data = {}, batch()
    for target, loss in losses.items():
        loss.make_value_estimator(gamma=0.97)
        SoftUpdate(loss, tau=0.01)  # a target updater, as in training
        torch.manual_seed(5)
        out[target] = loss(data.clone())
    log_beta = math.log(0.1)  # alpha_init
    torch.testing.assert_close(
        out[-4.0]["loss_alpha"] - out[None]["loss_alpha"],
        torch.tensor(-log_beta * (-4.0 + system.action_dim)),
    )
    for key in ("loss_actor", "loss_qvalue"):
        torch.testing.assert_close(out[-4.0][key], out[None][key])
    with pytest.raises(ValueError, match="target_entropy"):
        SACConfig(target_entropy=float("nan"))


def test_n_step_target_discounts_by_gamma_to_the_steps_to_the_bootstrap_state():
    # with steps_to_next_obs = k in the batch the target is r + gamma^k (1 - d) V(s') (the
    # critic's own Q = r + gamma (...) is unchanged): k = 1 is the one-step target itself, and
    # with the same draws, target - r scales by gamma^(k - 1); actor and temperature unchanged
    data, gamma = batch(), 0.97
    out, base = {}, spectral_loss()
    for steps in (None, 1, 3):
        loss = spectral_loss()
        loss.load_state_dict(base.state_dict())
        loss.make_value_estimator(gamma=gamma)
        td = data.clone()
        if steps is not None:
            td["steps_to_next_obs"] = torch.full((td.shape[0], 1), steps)
        torch.manual_seed(5)
        out[steps] = loss(td)
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "target_mean"):
        torch.testing.assert_close(out[1][key], out[None][key])
    for key in ("loss_actor", "loss_alpha"):
        torch.testing.assert_close(out[3][key], out[None][key])
    r = data["next", "reward"].mean()
    torch.testing.assert_close(
        out[3]["target_mean"] - r, gamma**2 * (out[None]["target_mean"] - r), rtol=1e-5, atol=1e-5
    )
    assert not torch.allclose(out[3]["loss_qvalue"], out[None]["loss_qvalue"])


def test_value_max_clips_the_bootstrapped_value_before_the_entropy_term():
    # a target critic far above the cap: target = r + gamma (1 - d) (cap - alpha log pi'), so
    # two caps below every bar Q differ by gamma (cap1 - cap2) per live sample, with the same
    # draws; a cap above every bar Q changes nothing; the actor's loss never changes
    data, gamma = batch(), 0.97
    base = spectral_loss()
    base.target_qvalue_network_params["module", "head", "bias"].data.fill_(1e3)
    out = {}
    for cap in (None, 1e9, 0.0, -5.0):
        loss = spectral_loss(value_max=cap)
        loss.load_state_dict(base.state_dict())
        torch.manual_seed(5)
        out[cap] = loss(data.clone())
    live = (~data["next", "terminated"]).float().mean()
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "target_mean"):
        torch.testing.assert_close(out[1e9][key], out[None][key])
    torch.testing.assert_close(
        out[0.0]["target_mean"] - out[-5.0]["target_mean"], gamma * 5.0 * live
    )
    assert out[0.0]["target_mean"] < out[None]["target_mean"] - 100
    torch.testing.assert_close(out[0.0]["loss_actor"], out[None]["loss_actor"])
    with pytest.raises(ValueError, match="value_max"):
        spectral_loss(value_max=float("nan"))


def test_value_cap_of_the_config_is_the_scaled_reward_bound_over_one_minus_gamma():
    from sdec_trl.training import SACConfig
    from sdec_trl.training.sac import make_sac_components

    config = SACConfig(num_features=32, actor_hidden=(32, 32), value_cap=True, reward_scale=3.0)
    assert make_sac_components(config, ENV.system)["loss"].value_max == 0.0
    assert make_sac_components(SACConfig(num_features=32), ENV.system)["loss"].value_max is None
    shifted = copy.copy(ENV.system)
    shifted.reward_max = 0.5
    loss = make_sac_components(config, shifted)["loss"]
    assert loss.value_max == pytest.approx(3.0 * 0.5 / (1 - ENV.system.gamma))
    # a negative bound: an endless episode earns reward_max / (1 - gamma), one that can end
    # after a step earns reward_max, the larger
    shifted.reward_max = -0.5
    loss = make_sac_components(config, shifted)["loss"]
    assert loss.value_max == pytest.approx(3.0 * -0.5 / (1 - ENV.system.gamma))
    shifted._termination = lambda s: s[..., 0] > 10
    assert make_sac_components(config, shifted)["loss"].value_max == pytest.approx(3.0 * -0.5)
    shifted.reward_max = None
    with pytest.raises(ValueError, match="value_cap=True needs a bound on the rewards"):
        make_sac_components(config, shifted)


@pytest.mark.parametrize(
    "make",
    [
        lambda: spectral_loss("rff"),
        lambda: spectral_loss("nystrom", normalize=True),
        lambda: spectral_loss("rff", normalize=True, heads=2),
        lambda: spectral_loss("rff", normalize=True, prior=True),
    ],
    ids=["rff", "nystrom-normalised", "independent-heads", "value-prior"],
)
def test_fit_critic_is_the_ridge_least_squares_fit_of_the_soft_targets(make):
    """fit_critic's heads equal an independent solve (numpy's lstsq on the design augmented by
    ridge rows, the bias unpenalised) of (y - c r) / gamma on each head's features, with y the
    soft target of the same draws; its Q has the smallest regularised residual: moving any
    head's weights raises it."""
    import numpy as np

    loss, lam = make(), 0.05
    critic = loss.qvalue_network.module
    params = loss.qvalue_network_params["module"]
    if critic.normalize:  # a gain away from one: the fit must divide it out of w
        params["gain"].data.copy_(torch.linspace(0.5, 2.0, params["gain"].shape[-1]))
    torch.nn.init.normal_(loss.target_qvalue_network_params["module", "head", "weight"])
    data = batch(25)
    torch.manual_seed(5)
    target = loss.soft_target(data).double()
    torch.manual_seed(5)
    out = loss.fit_critic(data, ridge=lam)
    psi, cr = critic.embed(data["state"], data["action"])
    z = ((target - cr.double()) / critic.discount).numpy()
    n = psi.shape[0]
    blocks = psi.double().reshape(n, critic.heads, -1)
    weight, bias = (t.detach() for t in critic._head_weights(params))
    for j in range(params["head", "weight"].shape[0]):
        x = blocks[:, j % critic.heads].numpy()
        k = x.shape[1]
        design = np.concatenate([x, np.ones((n, 1))], 1) / math.sqrt(n)
        ridge_rows = np.concatenate([math.sqrt(lam) * np.eye(k), np.zeros((k, 1))], 1)
        theta = np.linalg.lstsq(
            np.concatenate([design, ridge_rows]),
            np.concatenate([z / math.sqrt(n), np.zeros(k)]),
            rcond=None,
        )[0]
        np.testing.assert_allclose(weight[j].double().numpy(), theta[:-1], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(float(bias[j]), theta[-1], rtol=1e-4, atol=1e-4)
    q = critic.values(data["state"], data["action"], params).detach().double()
    rms = (q - target).pow(2).mean(-1).sqrt()
    assert out["fit_residual_rms"] == pytest.approx(float(rms.max()), rel=1e-4)

    def objective(w):  # the regularised mean-squared residual on Q's scale / gamma^2, head 0
        pred = blocks[:, 0] @ w + bias[0].double()
        return float((pred - torch.as_tensor(z)).pow(2).mean() + lam * w.pow(2).sum())

    best = objective(weight[0].double())
    for seed in range(5):
        step = 1e-2 * torch.randn(weight.shape[-1], generator=torch.Generator().manual_seed(seed))
        assert objective(weight[0].double() + step.double()) > best


@pytest.mark.parametrize("make", [spectral_loss, lambda: spectral_loss(heads=2)])
def test_fit_critic_anchored_at_the_heads_keeps_them_under_a_large_ridge(make):
    """anchor="heads": under a ridge that dwarfs the data every head keeps its own weights
    (the twin heads stay different, where the plain ridge sends both to zero) and only the
    unpenalised bias moves to the targets' level."""
    loss = make()
    critic = loss.qvalue_network.module
    params = loss.qvalue_network_params["module"]
    torch.nn.init.normal_(params["head", "weight"])
    before = critic._head_weights(params)[0].detach().clone()
    assert not torch.allclose(before[0], before[1])
    data = batch(25)
    torch.manual_seed(0)
    loss.fit_critic(data, ridge=1e9, anchor="heads")
    after, bias = (t.detach() for t in critic._head_weights(params))
    torch.testing.assert_close(after, before, rtol=1e-5, atol=1e-6)
    psi, cr = critic.embed(data["state"], data["action"])
    torch.manual_seed(0)
    target = loss.soft_target(data)
    z = (target - cr) / critic.discount
    mean_psi = psi.mean(0).reshape(critic.heads, -1).expand(after.shape[0], -1)
    level = z.mean() - (mean_psi * after).sum(-1)  # the bias that centres each head's fit
    torch.testing.assert_close(bias[:, 0], level, rtol=1e-3, atol=1e-3)
    loss.fit_critic(data, ridge=1e9)
    assert critic._head_weights(params)[0].abs().max() < 1e-6


def test_fit_critic_refuses_the_mlp_critic_and_a_negative_ridge():
    with pytest.raises(ValueError, match="fit_critic needs a SpectralCritic"):
        mlp_loss().fit_critic(batch(), ridge=0.1)
    with pytest.raises(ValueError, match="ridge"):
        spectral_loss().fit_critic(batch(), ridge=-1.0)
    with pytest.raises(ValueError, match="anchor must be 'zero' or 'heads'"):
        spectral_loss().fit_critic(batch(), ridge=1.0, anchor="prior")
    from sdec_trl.training import SACConfig

    with pytest.raises(ValueError, match="critic_fit='lstsq' solves the spectral critic"):
        SACConfig(features="mlp", critic_fit="lstsq")
    with pytest.raises(ValueError, match="critic_fit_anchor must be 'zero' or 'heads'"):
        SACConfig(critic_fit="lstsq", critic_fit_anchor="prior")
    with pytest.raises(ValueError, match="critic_fit must be 'sgd' or 'lstsq'"):
        SACConfig(critic_fit="adam")
    with pytest.raises(ValueError, match="critic_window"):
        SACConfig(critic_fit="lstsq", critic_window=0)


def test_centred_ridge_fit_shrinks_the_weights_and_leaves_the_bias_free():
    """On centred, orthogonal features of variances s_i the ridge fit is w_i = s_i / (s_i +
    lambda) w*_i (the closed form), a constant added to the targets moves only the bias, and a
    stack of feature blocks gives one independent fit per block."""
    n, lam = 400, 0.5
    q, _ = torch.linalg.qr(torch.randn(n, 3, dtype=torch.float64))
    q = q - q.mean(0)  # centred (the columns stay orthogonal to within the mean's removal)
    q, _ = torch.linalg.qr(q)
    variances = torch.tensor([4.0, 1.0, 0.25], dtype=torch.float64)
    psi = q * (variances * n).sqrt()  # C^T C / n = diag(variances)
    w_star = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    z = psi @ w_star
    w, b = centred_ridge_fit(psi, z, lam)
    torch.testing.assert_close(w, variances / (variances + lam) * w_star)
    w2, b2 = centred_ridge_fit(psi, z + 7.0, lam)
    torch.testing.assert_close(w2, w)
    torch.testing.assert_close(b2, b + 7.0)
    stacked, bias = centred_ridge_fit(torch.stack([psi, 2.0 * psi]), z, 0.0)
    torch.testing.assert_close(stacked, torch.stack([w_star, w_star / 2.0]))
    assert bias.shape == (2, 1)
    # anchored at w0 the shrinkage is toward w0: w_i = (s_i w*_i + lambda w0_i) / (s_i + lambda),
    # one fit per anchor row on one shared block
    w0 = torch.tensor([[0.0, 0.0, 0.0], [2.0, 2.0, -1.0]], dtype=torch.float64)
    anchored, anchored_bias = centred_ridge_fit(psi.unsqueeze(0), z, lam, anchor=w0)
    expected = (variances * w_star + lam * w0) / (variances + lam)
    torch.testing.assert_close(anchored, expected)
    torch.testing.assert_close(anchored[0], w)
    assert anchored_bias.shape == (2, 1)
    with pytest.raises(ValueError, match="anchor must end with the 3 features"):
        centred_ridge_fit(psi, z, lam, anchor=torch.zeros(4))
    with pytest.raises(ValueError, match=r"targets must have shape \[400\]"):
        centred_ridge_fit(psi, z[:10], lam)
    with pytest.raises(ValueError, match="ridge"):
        centred_ridge_fit(psi, z, -1.0)


def test_centred_ridge_fit_of_two_heads_on_two_threads_equals_one_fit_per_head():
    """The twin heads' fit ([2, n, k], k = 256) on two threads equals each head's own fit on one
    thread: torch's batched LU races there (pytorch/pytorch#142815; the pendubot's recipe
    stopped at its first least-squares round), the Cholesky solve does not. With ridge 0 on
    rank-deficient features the fit is the minimum-norm one: finite, and exact on targets in
    the features' span."""
    g = torch.Generator().manual_seed(3)
    n, k, lam = 1200, 256, 1e-3
    psi = torch.randn(2, n, k, generator=g, dtype=torch.float64)
    z = psi[0] @ torch.randn(k, generator=g, dtype=torch.float64) + 0.1 * torch.randn(
        n, generator=g, dtype=torch.float64
    )
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        w, b = centred_ridge_fit(psi, z, lam)
        low = torch.randn(2, n, 8, generator=g, dtype=torch.float64) @ torch.randn(
            8, k, generator=g, dtype=torch.float64
        )
        in_span = low[0] @ torch.randn(k, generator=g, dtype=torch.float64) + 2.0
        w_low, b_low = centred_ridge_fit(low, in_span, 0.0)
        torch.set_num_threads(1)
        per_head = [centred_ridge_fit(psi[j], z, lam) for j in range(2)]
    finally:
        torch.set_num_threads(threads)
    torch.testing.assert_close(w, torch.stack([p[0] for p in per_head]), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(b, torch.stack([p[1] for p in per_head]), rtol=1e-10, atol=1e-12)
    assert torch.isfinite(w_low).all()
    fitted = (low[0] @ w_low[0].unsqueeze(-1)).squeeze(-1) + b_low[0]
    torch.testing.assert_close(fitted, in_span, rtol=0, atol=1e-8)


def _lookahead_by_hand(loss, system, td, horizon, alpha, seed, reward_scale=1.0):
    """The actor loss of ``actor_horizon = horizon`` restated step by step, with the draws of
    ``SpectralSACLoss.forward`` in its order (the target's, then the actor's at ``s``, then per
    model step the noise and the actor's)."""
    critic = loss.qvalue_network.module
    heads = loss.qvalue_network_params["module"]
    actor = loss.actor_network

    def pi(obs, eps):
        loc, scale = actor.module[0].module(obs)
        low, high = loss.action_low, loss.action_high
        u = loc + scale * eps
        half = (high - low) / 2
        a = low + half * (torch.tanh(u) + 1)
        logp = torch.distributions.Normal(loc, scale).log_prob(u) - torch.log(
            half * (1 - torch.tanh(u) ** 2)
        )
        return a, logp.sum(-1)

    def q_min(s, a):
        return critic.values(s, a, heads).min(0)[0]

    torch.manual_seed(seed)
    torch.randn(td.shape[0], 1)  # the target's draw
    s = td["state"]
    a, logp = pi(td["observation"], torch.randn(td.shape[0], 1))
    total, alive, discount = torch.zeros(td.shape[0]), torch.ones(td.shape[0]), 1.0
    for _ in range(horizon - 1):
        r = system.reward(s, a)
        s_next = system.dynamics(s, a)
        if bool((system.noise_std > 0).any()):  # no draw for a deterministic system
            s_next = s_next + torch.randn_like(s) * system.noise_std.to(s.dtype)
        r, failed = system.failure_step(r, s_next)
        total = total + alive * discount * (alpha * logp - reward_scale * r)
        alive = alive * (~failed).float()
        s = torch.where(alive.bool().unsqueeze(-1), s_next, s)
        discount *= critic.discount
        a, logp = pi(system.observe(s), torch.randn(td.shape[0], 1))
    total = total + alive * discount * (alpha * logp - q_min(s, a))
    return total.mean()


@pytest.mark.parametrize("horizon", [2, 4])
def test_actor_horizon_is_the_soft_value_expanded_through_the_noisy_model(horizon):
    # pendulum, sigma 1: L_pi = sum_t gamma^t (alpha log pi(a_t|s_t) - c r_t) + gamma^(H-1) (alpha
    # log pi - min_j Q_j) along s_{t+1} = f(s_t, a_t) + eps_t, with a reward scale c
    system = ENV.system

    def make(h):
        torch.manual_seed(2)
        critic = TensorDictModule(
            SpectralCritic(RandomFourierFeatures(system, 32, seed=0), reward_scale=2.0),
            in_keys=["state", "action"],
            out_keys=["state_action_value"],
        )
        loss = SpectralSACLoss(
            make_actor(system, hidden=(32, 32)), critic, alpha_init=0.3, actor_horizon=h
        )
        loss.make_value_estimator(gamma=0.97)
        SoftUpdate(loss, tau=0.01)
        return loss

    loss, one = make(horizon), make(1)
    td = batch()
    torch.manual_seed(11)
    out = loss(td.clone())
    expected = _lookahead_by_hand(loss, system, td, horizon, 0.3, 11, reward_scale=2.0)
    torch.testing.assert_close(out["loss_actor"], expected.detach(), rtol=1e-5, atol=1e-5)
    # the critic's and the temperature's losses are those of horizon 1 (same draws up to there)
    torch.manual_seed(11)
    ref = one(td.clone())
    for key in ("loss_qvalue", "loss_alpha", "entropy"):
        torch.testing.assert_close(out[key], ref[key], msg=key)
    assert not torch.allclose(out["loss_actor"], ref["loss_actor"])


def test_actor_horizon_stops_a_rollout_at_a_failure_with_its_failure_reward():
    # the pendubot with termination: from link 1 lying flat every first step fails, so the loss
    # is alpha log pi(a_0 | s_0) - r_fail (nothing after the failure counts); from upright none
    # fails within the horizon and the expansion runs to its end
    system = make_env("pendubot", num_envs=4, terminate=True, failure_reward=-50.0).system
    critic = TensorDictModule(
        SpectralCritic(RandomFourierFeatures(system, 32, seed=0)),
        in_keys=["state", "action"],
        out_keys=["state_action_value"],
    )
    torch.manual_seed(2)
    loss = SpectralSACLoss(
        make_actor(system, hidden=(32, 32)), critic, alpha_init=0.2, actor_horizon=3
    )
    loss.make_value_estimator(gamma=0.99)
    SoftUpdate(loss, tau=0.01)
    env = make_env("pendubot", num_envs=4, seed=0, terminate=True, failure_reward=-50.0)
    td = env.rollout(2, break_when_any_done=False).reshape(-1)
    for falling in (True, False):
        data = td.clone()
        if falling:  # theta1 = -0.05 moving down fast: out of [0, pi] after one step
            data["state"] = torch.tensor([-0.05, 0.0, -3.0, 0.0]).expand(8, 4).clone()
            data["observation"] = system.observe(data["state"])
        torch.manual_seed(4)
        out = loss(data.clone())
        expected = _lookahead_by_hand(loss, system, data, 3, 0.2, 4)
        torch.testing.assert_close(out["loss_actor"], expected.detach(), rtol=1e-5, atol=1e-5)
        if falling:
            torch.manual_seed(4)
            torch.randn(8, 1)
            loc, scale = loss.actor_network.module[0].module(data["observation"])
            _, logp = tanh_normal_rsample(
                loc, scale, loss.action_low, loss.action_high, torch.randn(8, 1)
            )
            torch.testing.assert_close(
                out["loss_actor"], (0.2 * logp + 50.0).mean().detach(), rtol=1e-5, atol=1e-5
            )


def test_actor_horizon_gradient_reaches_the_actor_through_the_model():
    loss = spectral_loss(actor_horizon=3)
    out = loss(batch())
    out["loss_actor"].backward()
    grads = [p.grad for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    for p in loss.qvalue_network_params.values(True, True):
        assert p.grad is None or float(p.grad.abs().sum()) == 0.0


def test_actor_horizon_is_refused_below_one_and_for_the_mlp_critic():
    with pytest.raises(ValueError, match="actor_horizon must be an integer >= 1"):
        spectral_loss(actor_horizon=0)
    critic = TensorDictModule(
        MLPCritic(3, 1, hidden=(16,)),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )
    with pytest.raises(ValueError, match="actor_horizon=2 rolls the actor through the known model"):
        SpectralSACLoss(make_actor(ENV.system, hidden=(8,)), critic, actor_horizon=2)
