"""A user's ControlSystem from plain torch functions, and its validation at construction."""

import math

import pytest
import torch

from sdec_trl import ControlSystem, make_env


def f(s, a):
    pos, vel = s.unbind(-1)
    vel = vel + 0.1 * (a[..., 0] - 0.5 * vel)
    return torch.stack([pos + 0.1 * vel, vel], -1)


def r(s, a):
    return -(s[..., 0] ** 2) - 0.01 * a[..., 0] ** 2


def s0(batch_size, generator):
    return torch.rand(batch_size, 2, generator=generator, device=generator.device) - 0.5


def build(**over):
    kw = dict(
        name="mass",
        state_dim=2,
        action_dim=1,
        dynamics=f,
        reward=r,
        sample_initial_state=s0,
        action_low=[-1.0],
        action_high=[1.0],
        noise_std=[0.0, 0.01],
        horizon=50,
        dt=0.1,
    )
    kw.update(over)
    return ControlSystem(**kw)


def test_user_system_runs_in_batched_env():
    system = build()
    assert system.obs_dim == 2
    env = make_env(system, num_envs=32, seed=0)
    roll = env.rollout(50)
    assert roll.shape == (32, 50)
    assert roll["next", "truncated"][:, -1].all()
    # the reward is the user's reward on the pre-step state and the clipped action
    torch.testing.assert_close(
        roll["next", "reward"][..., 0], r(roll["state"], roll["action"].clamp(-1, 1))
    )


def test_user_system_is_differentiable_in_the_action():
    system = build()
    a = torch.zeros(3, 1, requires_grad=True)
    system.dynamics(torch.zeros(3, 2), a)[:, 1].sum().backward()
    torch.testing.assert_close(a.grad, torch.full((3, 1), 0.1))


@pytest.mark.parametrize(
    "over,match",
    [
        (
            dict(dynamics=lambda s, a: s[..., :1]),
            r"dynamics\(state, action\) returned shape \(3, 1\); expected \(3, 2\) = \(batch, state_dim\)",
        ),
        (
            dict(dynamics=lambda s, a: s.double()),
            r"dynamics\(state, action\) returned dtype torch.float64.*expected torch.float32",
        ),
        (dict(dynamics=lambda s, a: s / 0.0), r"dynamics\(state, action\) returned non-finite"),
        (
            dict(dynamics=lambda s, a: s.numpy()),
            r"dynamics\(state, action\) must return a torch.Tensor",
        ),
        (
            dict(reward=lambda s, a: s.sum(-1, keepdim=True)),
            r"reward\(state, action\) returned shape \(3, 1\); expected \(3,\) = \(batch,\)",
        ),
        (
            dict(observe=lambda s: s.sum(-1)),
            r"observe\(state\) returned \(3,\).*expected shape \(3, obs_dim\)",
        ),
        (
            dict(sample_initial_state=lambda b, g: torch.zeros(b, 3)),
            r"sample_initial_state\(batch_size, generator\) returned shape \(3, 3\); expected \(3, 2\)",
        ),
        (dict(action_low=[-1.0, -1.0]), r"action_low must have length 1"),
        (dict(action_high=[1.0, 1.0, 1.0]), r"action_high must have length 1"),
        (dict(action_low=[2.0]), r"action_low must be below action_high"),
        (dict(noise_std=[0.1]), r"noise_std must have length 2"),
        (dict(noise_std=[0.1, -0.1]), r"noise_std must be non-negative"),
        (dict(horizon=0), r"horizon must be an integer >= 1"),
        (dict(dt=0.0), r"dt must be a finite number > 0"),
        (dict(gamma=1.0), r"gamma must lie in \(0, 1\)"),
        (dict(state_dim=0), r"state_dim must be an integer >= 1"),
        (dict(dynamics=None), r"dynamics must be callable"),
        (dict(termination=lambda s: s[..., 0] > 0.4), None),
        (
            dict(termination=lambda s: s[..., 0]),
            r"termination\(next_state\) returned shape \(3,\) and dtype torch.float32; expected a torch.bool tensor",
        ),
        (
            dict(termination_reward=-10.0),
            r"termination_reward was given without a termination function",
        ),
        (dict(target_state=[0.0, 0.0]), r"target_state and target_action must be given together"),
        (
            dict(observation_low=[0.0], observation_high=[1.0]),
            r"observation_low must have length 2",
        ),
    ],
)
def test_validation_errors_name_the_function_and_expected_shape(over, match):
    if match is None:  # a valid boolean termination builds fine
        assert build(**over).has_termination
        return
    with pytest.raises(ValueError, match=match):
        build(**over)


def test_env_raises_on_non_finite_state():
    def blowup(s, a):
        return s * 1e30 * 1e30

    system = build()  # valid at the probe
    system._dynamics = blowup  # a user function that only misbehaves later
    env = make_env(system, num_envs=4, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(4, 1)
    with pytest.raises(
        ValueError,
        match=r"next state .* of system 'mass' is not finite at env indices \[0, 1, 2, 3\]",
    ):
        env.step(td)


def test_env_raises_on_non_finite_action():
    env = make_env(build(), num_envs=2, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[0.0], [float("nan")]])
    with pytest.raises(
        ValueError, match=r"not finite at env indices \[1\].*action itself was not finite"
    ):
        env.step(td)


def test_state_error_wraps_only_the_angle_coordinates():
    system = build(angle_coordinates=[0])
    assert system.angle_coordinates == (0,)
    x = torch.tensor([[2 * math.pi + 0.25, 7.0], [-math.pi - 0.5, -7.0]], dtype=torch.float64)
    ref = torch.tensor([0.0, 1.0], dtype=torch.float64)
    err = system.state_error(x, ref)
    torch.testing.assert_close(
        err, torch.tensor([[0.25, 6.0], [math.pi - 0.5, -8.0]], dtype=torch.float64)
    )
    # the plain difference without angle coordinates
    torch.testing.assert_close(build().state_error(x, ref), x - ref)
    assert build().angle_coordinates is None
    # differentiable, slope 1, and batched against a batch of references
    y = x.clone().requires_grad_(True)
    system.state_error(y, x.flip(0)).sum().backward()
    torch.testing.assert_close(y.grad, torch.ones_like(x))


@pytest.mark.parametrize(
    "value,match",
    [
        ([2], r"angle_coordinates must be a sequence of unique integers in \[0, 2\)"),
        ([-1], r"angle_coordinates must be a sequence of unique integers in \[0, 2\)"),
        ([0, 0], r"got the repeated indices \[0, 0\]"),
        ([0.5], r"angle_coordinates must be a sequence of unique integers"),
        ([True], r"angle_coordinates must be a sequence of unique integers"),
        ("0", r"angle_coordinates must be a sequence of unique integers"),
        (0, r"angle_coordinates must be a sequence of unique integers"),
    ],
)
def test_angle_coordinates_are_validated_at_construction(value, match):
    with pytest.raises(ValueError, match=match):
        build(angle_coordinates=value)


def test_reward_max_bounds_the_probe_rewards_and_the_failure_reward():
    assert build().reward_max is None
    assert build(reward_max=0.0).reward_max == 0.0
    # the probe batch's rewards lie above -0.5 ** 2 - 0.01 = -0.26
    with pytest.raises(ValueError, match="reward_max"):
        build(reward_max=-1.0)
    with pytest.raises(ValueError, match="reward_max"):
        build(reward_max=math.inf)
    with pytest.raises(ValueError, match=r"termination_reward .* exceeds reward_max"):
        build(
            reward_max=0.0,
            termination=lambda s: s[..., 0].abs() > 10,
            termination_reward=1.0,
        )


def test_builtin_systems_declare_their_rewards_costs():
    from sdec_trl.systems import SYSTEMS, make_system

    for name in SYSTEMS:
        system = make_system(name)
        assert system.reward_max == 0.0, name
        state = system.sample_initial_state(256, torch.Generator().manual_seed(0))
        low, high = system.action_low.float(), system.action_high.float()
        action = low + (high - low) * torch.rand(256, system.action_dim)
        assert (system.reward(state, action) <= 0).all(), name


def test_a_linearisation_under_torch_func_leaves_no_wrapper_in_the_systems_caches():
    """The LQR's vmap-of-jacrev linearisation is often the first float64 call on a system: the
    action-bound and angle-mask caches must not keep the transform's wrapped tensors (a later
    deepcopy of the system, as a loss's copy does, failed: "Cannot access storage of
    TensorWrapper")."""
    import copy

    from torch._C._functorch import is_functorch_wrapped_tensor

    from sdec_trl import make_system
    from sdec_trl.baselines.lqr import linear_quadratic_model

    system = make_system("pendulum")
    linear_quadratic_model(system)  # float64, inside torch.func transforms
    copy.deepcopy(system)
    clipped = system.clip_action(torch.full((2, 1), 5.0, dtype=torch.float64))
    assert not is_functorch_wrapped_tensor(clipped) and clipped.max() == 2.0
    error = system.state_error(torch.tensor([[7.0, 0.0]], dtype=torch.float64), system.target_state)
    assert not is_functorch_wrapped_tensor(error)
