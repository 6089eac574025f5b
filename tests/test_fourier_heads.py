"""The fused heads on layer-normalised random features: the same values and gradients as the
LayerNorm and linear head they replace (eager and compiled), in the critic and the SAC loss."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.objectives import SoftUpdate

from sdec_trl import make_env
from sdec_trl.losses import SpectralSACLoss
from sdec_trl.modules import SpectralCritic, make_actor
from sdec_trl.modules.fourier_heads import normalized_fourier_heads
from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures

F64 = torch.float64


def _problem(dtype=F64, batch=37, d=7, m=96, heads=2):
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(batch, d, generator=gen, dtype=dtype) * 3.0
    omega = torch.randn(d, m, generator=gen, dtype=dtype)
    phase = torch.rand(m, generator=gen, dtype=dtype) * 2 * math.pi
    weight = torch.randn(heads, m, generator=gen, dtype=dtype)
    bias = torch.randn(heads, generator=gen, dtype=dtype)
    upstream = torch.randn(batch, heads, generator=gen, dtype=dtype)
    return z, omega, phase, weight, bias, upstream


def _reference(z, omega, phase, weight, bias):
    psi = torch.nn.functional.layer_norm(torch.cos(z @ omega + phase), (omega.shape[1],))
    return psi @ weight.T + bias


def _value_and_grads(fn, z, weight, bias, upstream):
    z, weight, bias = (t.clone().requires_grad_() for t in (z, weight, bias))
    out = fn(z, weight, bias)
    return (out.detach(), *torch.autograd.grad((out * upstream).sum(), (z, weight, bias)))


@pytest.mark.parametrize("compiled", [False, True])
def test_values_and_gradients_equal_layer_norm_and_linear_head(compiled):
    z, omega, phase, weight, bias, upstream = _problem()
    ref = _value_and_grads(
        lambda z, w, b: _reference(z, omega, phase, w, b), z, weight, bias, upstream
    )

    def fused(z, w, b):
        return normalized_fourier_heads(z, omega, phase, w, b)

    got = _value_and_grads(torch.compile(fused) if compiled else fused, z, weight, bias, upstream)
    for name, a, b in zip(("value", "d z", "d weight", "d bias"), got, ref):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=name)


def test_gradients_pass_the_finite_difference_check():
    z, omega, phase, weight, bias, _ = _problem(batch=5, m=24)
    assert torch.autograd.gradcheck(
        lambda z, w, b: normalized_fourier_heads(z, omega, phase, w, b),
        (z.requires_grad_(), weight.requires_grad_(), bias.requires_grad_()),
    )


def test_batch_dimensions_and_bad_shapes():
    z, omega, phase, weight, bias, _ = _problem(dtype=torch.float32, batch=12)
    out = normalized_fourier_heads(z.reshape(3, 4, -1), omega, phase, weight, bias)
    torch.testing.assert_close(
        out, _reference(z, omega, phase, weight, bias).reshape(3, 4, 2), rtol=1e-4, atol=1e-4
    )
    with pytest.raises(ValueError, match=r"z \[\*B, d\], omega \[d, m\] and phase \[m\]"):
        normalized_fourier_heads(z[:, :3], omega, phase, weight, bias)
    with pytest.raises(ValueError, match=r"weight must be \[N, m = 96\]"):
        normalized_fourier_heads(z, omega, phase, weight[:, :10], bias)


ENV = make_env("quadrotor2d", num_envs=4, sigma=1.0, seed=0)


def _critic(fuse, features=None):
    features = features or RandomFourierFeatures(ENV.system, 64, seed=0, dtype=F64)
    torch.manual_seed(3)
    critic = SpectralCritic(features, normalize=True, scale=10.0, reward_scale=2.0, fuse=fuse)
    with torch.no_grad():
        critic.gain.uniform_(0.5, 1.5)
    return critic


def test_fused_critic_values_equal_the_materialised_features():
    data = ENV.rollout(6, break_when_any_done=False).reshape(-1)
    s, a = data["state"].double(), data["action"].double()
    fused, plain = _critic(True), _critic(False)
    assert fused.fused and not plain.fused
    for params in (
        TensorDict.from_module(plain).unsqueeze(0),  # the modules' own parameters (equal)
        SpectralSACLoss(
            make_actor(ENV.system), TensorDictModule(fused, ["state", "action"], ["q"])
        ).qvalue_network_params.get("module"),  # two heads, as the loss holds them
    ):
        torch.testing.assert_close(
            fused.values(s, a, params), plain.values(s, a, params), rtol=1e-9, atol=1e-9
        )
    own = TensorDict.from_module(plain).unsqueeze(0)
    torch.testing.assert_close(fused.ensemble_forward(s, a, own)[0], plain(s, a))
    # what is not fused falls back: several feature blocks, alpha > 0, Nystrom, no LayerNorm
    assert not SpectralCritic(
        RandomFourierFeatures(ENV.system, 64, seed=0), normalize=True, heads=2
    ).fused
    assert not SpectralCritic(
        RandomFourierFeatures(ENV.system, 64, alpha=0.5, seed=0), normalize=True
    ).fused
    assert not SpectralCritic(
        NystromFeatures(ENV.system, 16, num_landmarks=32, seed=0), normalize=True
    ).fused
    assert not SpectralCritic(RandomFourierFeatures(ENV.system, 64, seed=0)).fused


def test_sac_loss_and_its_gradients_equal_with_and_without_fusion():
    data = ENV.rollout(8, break_when_any_done=False).reshape(-1)
    data = data.apply(lambda t: t.double() if t.is_floating_point() else t)
    results = []
    for fuse in (True, False):
        critic = TensorDictModule(_critic(fuse), ["state", "action"], ["state_action_value"])
        torch.manual_seed(4)
        loss = SpectralSACLoss(make_actor(ENV.system).double(), critic, alpha_init=0.1)
        loss.make_value_estimator(gamma=0.99)
        SoftUpdate(loss, tau=0.01)  # a target updater, as in training
        torch.manual_seed(5)
        out = loss(data.clone())
        total = out["loss_actor"] + out["loss_qvalue"]
        params = [p for p in loss.parameters() if p.requires_grad]
        grads = torch.autograd.grad(total, params, allow_unused=True)
        results.append((out, grads))
    (fused, g_fused), (plain, g_plain) = results
    for key in ("loss_actor", "loss_qvalue", "q_mean", "target_mean"):
        torch.testing.assert_close(fused[key], plain[key], rtol=1e-9, atol=1e-9, msg=key)
    assert sum(g is not None for g in g_fused) >= 8  # actor, critic heads and gain
    for a, b in zip(g_fused, g_plain):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)
