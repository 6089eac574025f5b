"""Reflection symmetry: the built-ins' reflections, the averaged features and the equivariant actor."""

import math

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from sdec_trl import ControlSystem, make_env, make_system
from sdec_trl.modules import ReflectionEquivariant, SpectralCritic, make_actor
from sdec_trl.systems import Reflection
from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures, SymmetrizedFeatures
from sdec_trl.transforms.kernels import gaussian_kernel

from .conftest import SYSTEM_NAMES

#: the built-ins with the training options that change their reward or termination
VARIANTS = [
    ("pendulum", {}),
    ("pendubot", {"terminate": True}),
    ("cartpole", {}),
    ("quadrotor2d", {"terminate": True, "training_cost": 300.0, "failure_region": "near"}),
]


@pytest.mark.parametrize(("name", "options"), VARIANTS)
@pytest.mark.parametrize("sigma", [0.0, 1.0])
def test_noisy_trajectories_of_mirrored_starts_actions_and_noise_stay_mirrored(
    name, options, sigma
):
    # s' = f(s, a) + eps: with R s_0, G a_t and the mirrored noise (R's linear part, a sign flip,
    # which leaves the diagonal Gaussian invariant) every step is mirrored, rewards equal
    system = make_system(name, sigma, **options)
    mirror = system.reflection
    gen = torch.Generator().manual_seed(1)
    s = system.sample_initial_state(64, gen, dtype=torch.float64)
    r = mirror.state_map(s)
    low, high = system.action_low.double(), system.action_high.double()
    for _ in range(40):
        a = low + (high - low) * torch.rand(
            64, system.action_dim, generator=gen, dtype=torch.float64
        )
        eps = system.noise_std.double() * torch.randn(s.shape, generator=gen, dtype=torch.float64)
        reward, mirrored_reward = system.reward(s, a), system.reward(r, mirror.action_map(a))
        torch.testing.assert_close(mirrored_reward, reward)
        s = system.dynamics(s, a) + eps
        r = system.dynamics(r, mirror.action_map(a)) + eps * eps.new_tensor(mirror.state_signs)
        torch.testing.assert_close(system.observe(r), mirror.observation_map(system.observe(s)))
        assert torch.equal(system.is_failure(r), system.is_failure(s))


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_the_goal_is_fixed_by_the_reflection(name):
    system = make_system(name)
    mirror = system.reflection
    goal = system.target_state.double()[None]
    torch.testing.assert_close(
        system.observe(mirror.state_map(goal)), system.observe(goal), atol=1e-12, rtol=0
    )
    torch.testing.assert_close(
        mirror.action_map(system.target_action.double()), system.target_action.double()
    )


def _mass(reward=None, reflection=None, dynamics=None, action_low=-1.0):
    """A damped point mass ``[position, velocity]`` pushed by a force in ``[action_low, 1]``."""

    def f(s, a):
        return torch.stack([s[..., 0] + 0.1 * s[..., 1], s[..., 1] + 0.1 * a[..., 0]], -1)

    return ControlSystem(
        name="mass",
        state_dim=2,
        action_dim=1,
        dynamics=dynamics or f,
        reward=reward or (lambda s, a: -(s**2).sum(-1)),
        sample_initial_state=lambda b, g: torch.rand(b, 2, generator=g, device=g.device) - 0.5,
        action_low=[action_low],
        action_high=[1.0],
        noise_std=[0.0, 0.1],
        horizon=20,
        dt=0.1,
        reflection=reflection,
    )


MIRROR = Reflection(state_signs=[-1, -1], observation_signs=[-1, -1], action_signs=[-1])


def test_a_user_system_with_its_reflection_is_built_and_a_false_one_is_refused():
    assert _mass(reflection=MIRROR).reflection is MIRROR
    with pytest.raises(
        ValueError, match=r"reflection is not a symmetry .*r\(R s, G a\) = r\(s, a\)"
    ):
        _mass(reward=lambda s, a: -((s[..., 0] - 1.0) ** 2), reflection=MIRROR)
    wrong_action = Reflection(state_signs=[-1, -1], observation_signs=[-1, -1], action_signs=[1])
    with pytest.raises(ValueError, match=r"obs\(f\(R s, G a\)\) = D obs\(f\(s, a\)\)"):
        _mass(reflection=wrong_action)
    wide = Reflection(state_signs=[-1, -1, 1], observation_signs=[-1, -1], action_signs=[-1])
    with pytest.raises(ValueError, match=r"reflection.state_signs has 3 entries; .* needs 2"):
        _mass(reflection=wide)
    with pytest.raises(ValueError, match=r"reflection must be a sdec_trl\.systems\.Reflection"):
        _mass(reflection=[-1, -1])


def test_a_float32_only_system_is_checked_in_float32():
    # a user's dynamics with a float32 matrix cannot run in float64: the check falls back
    matrix = torch.tensor([[1.0, 0.1], [-0.2, 0.97]])

    def f(s, a):
        return s @ matrix.T + torch.cat([torch.zeros_like(a), 0.1 * a], -1)

    def build(reward):
        return _mass(reward=reward, reflection=MIRROR, dynamics=f)

    with pytest.raises(RuntimeError):
        f(torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64))
    assert build(lambda s, a: -(s**2).sum(-1)).reflection is MIRROR
    with pytest.raises(ValueError, match=r"r\(R s, G a\) = r\(s, a\) fails"):
        build(lambda s, a: -((s[..., 0] - 1.0) ** 2))


def test_a_reflection_that_does_not_map_the_action_box_onto_itself_is_refused():
    with pytest.raises(ValueError, match=r"G must map the action box \[\[0.0\], \[1.0\]\] onto"):
        _mass(reflection=MIRROR, action_low=0.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"state_signs": [-1, 0.5]}, r"state_signs must be a non-empty sequence of \+1 / -1"),
        ({"state_signs": [], "observation_signs": []}, "state_signs must be a non-empty"),
        ({"state_offset": [0.0, 1.0, 2.0]}, "state_offset must be 2 finite numbers"),
        ({"state_signs": [-1, 1], "state_offset": [0.0, 1.0]}, "must be 0 where state_signs is"),
        ({"action_signs": [1, 1], "action_permutation": [0, 0]}, "must be a permutation of"),
        ({"action_signs": [1, -1], "action_permutation": [1, 0]}, "must be an involution"),
        (
            {"action_signs": [1, 1, 1], "action_permutation": [1, 2, 0]},
            "must be an involution",
        ),
    ],
)
def test_bad_reflections_are_refused_with_the_argument_named(kwargs, match):
    args = {"state_signs": [-1, -1], "observation_signs": [-1, -1], "action_signs": [-1]}
    with pytest.raises(ValueError, match=match):
        Reflection(**{**args, **kwargs})


def test_the_maps_are_involutions_and_swap_the_drones_rotors():
    mirror = make_system("quadrotor2d").reflection
    x = torch.randn(5, 6, dtype=torch.float64)
    a = torch.randn(5, 2, dtype=torch.float64)
    torch.testing.assert_close(mirror.state_map(mirror.state_map(x)), x)
    torch.testing.assert_close(mirror.action_map(a), a.flip(-1))
    pendubot = make_system("pendubot").reflection
    y = torch.randn(5, 4, dtype=torch.float64)
    torch.testing.assert_close(pendubot.state_map(y)[:, 0], math.pi - y[:, 0])
    torch.testing.assert_close(pendubot.state_map(pendubot.state_map(y)), y)


# ---------------------------------------------------------------------------- features
def _features(kind, system, m=64, **kw):
    if kind == "rff":
        return RandomFourierFeatures(system, m, bandwidth=1.0, alpha=0.0, seed=0, **kw)
    return NystromFeatures(system, m, num_landmarks=4 * m, bandwidth=1.0, alpha=0.0, seed=0, **kw)


@pytest.mark.parametrize("name", SYSTEM_NAMES)
@pytest.mark.parametrize("kind", ["rff", "nystrom"])
def test_symmetrized_embedding_and_critic_are_invariant_under_the_reflection(name, kind):
    system = make_system(name, 1.0)
    phi = SymmetrizedFeatures(_features(kind, system))
    mirror = system.reflection
    gen = torch.Generator().manual_seed(0)
    s = system.sample_initial_state(128, gen)
    a = system.action_low + (system.action_high - system.action_low) * torch.rand(
        128, system.action_dim, generator=gen
    )
    rs, ga = mirror.state_map(s), mirror.action_map(a)
    torch.testing.assert_close(phi.phi(rs, ga), phi.phi(s, a), atol=2e-5, rtol=1e-5)
    plain = _features(kind, system)
    psi = plain.phi(s, a)[:, :-1]
    assert (plain.phi(rs, ga)[:, :-1] - psi).abs().max() > 0.1 * psi.abs().max()  # these are not
    critic = SpectralCritic(phi, normalize=True, scale=10.0)
    torch.nn.init.normal_(critic.head.weight)
    torch.testing.assert_close(critic(rs, ga), critic(s, a), atol=1e-3, rtol=1e-5)


def test_symmetrized_random_features_reproduce_the_averaged_kernel_with_error_like_m_to_minus_half():
    system = make_system("pendulum")
    signs = torch.tensor(system.reflection.observation_signs, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(300, 3, generator=gen, dtype=torch.float64)
    y = signs * x + 0.6 * torch.randn(300, 3, generator=gen, dtype=torch.float64)  # near D x
    exact = 2 * (
        gaussian_kernel(x, y, 1.3).diagonal() + gaussian_kernel(x, signs * y, 1.3).diagonal()
    )

    def rms(m):
        errs = []
        for seed in range(6):
            phi = SymmetrizedFeatures(
                RandomFourierFeatures(
                    system, m, bandwidth=1.3, alpha=0.0, seed=seed, dtype=torch.float64
                )
            )
            approx = (2.0 / m) * (phi.feature_map(x) * phi.feature_map(y)).sum(-1)
            errs.append(((approx - exact) ** 2).mean())
        return math.sqrt(float(torch.stack(errs).mean()))

    e256, e4096 = rms(256), rms(4096)
    assert e4096 < 4.0 / math.sqrt(4096)  # four terms of variance <= 1 each
    assert 3.0 < e256 / e4096 < 5.3  # sqrt(4096 / 256) = 4


def test_symmetrized_features_in_a_transformed_env_and_their_errors():
    env = make_env("pendubot", num_envs=3, seed=0)
    phi = SymmetrizedFeatures(_features("nystrom", env.system))
    tenv = TransformedEnv(env, phi)
    check_env_specs(tenv)
    td = tenv.rollout(4)
    assert td["next", "features"].shape == (3, 4, 65)
    for mine, inner in zip(phi.coverage_box(), phi.inner.coverage_box(), strict=True):
        assert torch.equal(mine, inner)
    stats = phi.coverage(td["state"].reshape(-1, 4), td["action"].reshape(-1, 1))
    assert 0.0 < stats["kernel_captured"] <= 1.0
    with pytest.raises(ValueError, match="system 'mass' has no reflection"):
        SymmetrizedFeatures(_features("rff", _mass()))
    with pytest.raises(ValueError, match="features must be a SpectralFeatures transform"):
        SymmetrizedFeatures(torch.nn.Identity())
    with pytest.raises(ValueError, match="reflection is not a symmetry of system 'mass'"):
        wrong = Reflection(state_signs=[-1, -1], observation_signs=[-1, -1], action_signs=[1])
        SymmetrizedFeatures(_features("rff", _mass()), wrong)


# ---------------------------------------------------------------------------- actor
@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_the_equivariant_actor_maps_mirrored_observations_to_mirrored_actions(name):
    system = make_system(name)
    mirror = system.reflection
    torch.manual_seed(0)
    actor = make_actor(system, hidden=(32, 32), equivariant=True)
    net = actor.module[0].module
    assert isinstance(net[0], ReflectionEquivariant)
    obs = system.observe(system.sample_initial_state(16, torch.Generator().manual_seed(0)))
    loc, scale = net(obs)
    mloc, mscale = net(mirror.observation_map(obs))
    torch.testing.assert_close(mloc, mirror.action_map(loc))
    torch.testing.assert_close(mscale, mirror.permute(scale))
    goal = system.observe(system.target_state[None].float())
    goal_loc = net(goal)[0]
    if name == "quadrotor2d":  # the rotors swapped: equal thrusts at the hover
        torch.testing.assert_close(goal_loc[:, 0], goal_loc[:, 1])
    else:  # the torque or force negated: none at the goal, the goal's own action
        assert goal_loc.abs().max() < 1e-6
    plain = make_actor(system, hidden=(32, 32))
    ploc = plain.module[0].module(obs)[0]
    assert (
        plain.module[0].module(mirror.observation_map(obs))[0] - mirror.action_map(ploc)
    ).abs().max() > 1e-3


def test_an_equivariant_actor_needs_a_reflection():
    with pytest.raises(
        ValueError, match="equivariant=True needs a system with a reflection; 'mass'"
    ):
        make_actor(_mass(), equivariant=True)
    with pytest.raises(ValueError, match=r"reflection must be a sdec_trl\.systems\.Reflection"):
        ReflectionEquivariant(torch.nn.Identity(), None)
