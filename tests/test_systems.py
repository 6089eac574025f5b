"""The four benchmark systems: physics sanity and agreement with gymnasium."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from sdec_trl import make_env, make_system
from sdec_trl.systems import pendubot, quadrotor2d

from .conftest import SYSTEM_NAMES


# gymnasium returns float32 observations and squares a float32 torque: 1e-6 is float32 rounding
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 2e-3)])
def test_pendulum_reproduces_gymnasium_pendulum_v1(dtype, tol):
    ref = gym.make("Pendulum-v1").unwrapped
    obs_ref, _ = ref.reset(seed=123)
    env = make_env("pendulum", num_envs=1, sigma=0.0, seed=0, dtype=dtype)
    start = torch.as_tensor(ref.state, dtype=dtype)[None]
    td = env.reset(env.reset().set("state", start), set_state=True)
    np.testing.assert_allclose(td["observation"][0].numpy(), obs_ref, atol=tol)
    rng = np.random.default_rng(0)
    for t in range(200):
        a = rng.uniform(-2.5, 2.5, size=(1,)).astype(np.float32)  # also outside the box
        obs_ref, r_ref, _term, _trunc, _ = ref.step(a)
        td["action"] = torch.as_tensor(a, dtype=dtype)[None]
        td = env.step(td)
        nxt = td["next"]
        np.testing.assert_allclose(nxt["observation"][0].numpy(), obs_ref, atol=tol, rtol=tol)
        np.testing.assert_allclose(nxt["reward"].item(), r_ref, atol=tol, rtol=tol)
        assert not nxt["terminated"].item()
        assert nxt["truncated"].item() == (t == 199)
        td = td["next"].clone()


def test_pendulum_start_distribution_matches_gymnasium():
    system = make_system("pendulum")
    s = system.sample_initial_state(20000, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert s[:, 0].abs().max() <= math.pi and s[:, 1].abs().max() <= 1.0
    # uniform on [-pi, pi] x [-1, 1]: variances pi^2/3 and 1/3
    np.testing.assert_allclose(s.var(0).numpy(), [math.pi**2 / 3, 1 / 3], rtol=0.03)


def test_pendubot_conserves_energy_without_torque():
    system = make_system("pendubot", sigma=0.0)
    x = torch.tensor(
        [[math.pi / 2 + 0.4, 0.3, 0.0, 0.0], [math.pi / 2 - 0.2, -0.5, 1.0, -2.0]],
        dtype=torch.float64,
    )
    e0 = pendubot.mechanical_energy(x)
    u = torch.zeros(2, 1, dtype=torch.float64)
    swing = 0.0
    for _ in range(40):  # 2 seconds
        x = system.dynamics(x, u)
        swing = max(swing, float((pendubot.mechanical_energy(x) - e0).abs().max()))
    # RK4 with 4 sub-steps: a drift of a few 1e-9 on energies of about 0.15 J over 2 s
    assert swing < 1e-7
    # the motion is not trivial: the arm really moved
    assert (x[:, 0] - math.pi / 2).abs().min() > 0.05


def test_pendubot_energy_check_would_catch_a_wrong_integrator():
    """One explicit Euler step per control step visibly breaks energy conservation."""
    x = torch.tensor([[math.pi / 2 + 0.4, 0.3, 0.0, 0.0]], dtype=torch.float64)
    e0 = pendubot.mechanical_energy(x)
    tau = torch.zeros(1, dtype=torch.float64)
    for _ in range(40):
        x = x + pendubot.DT * pendubot._derivative(x, tau)
    assert float((pendubot.mechanical_energy(x) - e0).abs()) > 1e-4


def _pendubot_derivative_by_solve(x, tau):
    """The textbook ``M(q) q_ddot = [tau, 0] - C(q, q_dot) q_dot - G(q)``, solved by LU."""
    d1, d2, d3, d4, d5, g = (pendubot.D1, pendubot.D2, pendubot.D3, pendubot.D4, pendubot.D5,
                             pendubot.GRAVITY)  # fmt: skip
    th1, th2, w1, w2 = x.unbind(-1)
    c2, s2 = torch.cos(th2), torch.sin(th2)
    m = torch.stack(
        [torch.stack([d1 + d2 + 2 * d3 * c2, d2 + d3 * c2], -1),
         torch.stack([d2 + d3 * c2, d2 * torch.ones_like(c2)], -1)], -2,
    )  # fmt: skip
    c_qdot = torch.stack([-d3 * s2 * w2 * w1 - d3 * s2 * (w1 + w2) * w2, d3 * s2 * w1 * w1], -1)
    grav = torch.stack(
        [d4 * g * torch.cos(th1) + d5 * g * torch.cos(th1 + th2), d5 * g * torch.cos(th1 + th2)],
        -1,
    )
    rhs = torch.stack([tau, torch.zeros_like(tau)], -1) - c_qdot - grav
    qdd = torch.linalg.solve(m, rhs.unsqueeze(-1)).squeeze(-1)
    return torch.cat([x[..., 2:], qdd], -1)


def test_pendubot_closed_form_derivative_equals_the_textbook_solve_with_its_jacobian():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(64, 4, generator=gen, dtype=torch.float64) * torch.tensor(
        [3.0, 3.0, 10.0, 15.0], dtype=torch.float64
    )
    tau = torch.rand(64, generator=gen, dtype=torch.float64) - 0.5
    torch.testing.assert_close(
        pendubot._derivative(x, tau), _pendubot_derivative_by_solve(x, tau), rtol=1e-12, atol=1e-12
    )
    # the in-place operations keep autograd exact: Jacobians in the state and the torque agree
    for i in (0, 17, 63):
        args = (x[i : i + 1], tau[i : i + 1])
        got = torch.autograd.functional.jacobian(pendubot._derivative, args)
        want = torch.autograd.functional.jacobian(_pendubot_derivative_by_solve, args)
        for g_, w_ in zip(got, want, strict=True):
            torch.testing.assert_close(g_, w_, rtol=1e-10, atol=1e-10)
    assert torch.autograd.gradcheck(
        pendubot._derivative, (x[:4].requires_grad_(), tau[:4].requires_grad_())
    )


@pytest.mark.parametrize(
    "name,state",
    [
        ("pendubot", [math.pi / 2, 0.0, 0.0, 0.0]),
        ("pendubot", [-math.pi / 2, 0.0, 0.0, 0.0]),
        ("cartpole", [0.0, 0.0, math.pi, 0.0]),
        ("cartpole", [1.0, 0.0, 0.0, 0.0]),
        ("pendulum", [0.0, 0.0]),
    ],
)
def test_equilibria_are_equilibria(name, state):
    system = make_system(name)
    x = torch.tensor([state], dtype=torch.float64)
    u = torch.zeros(1, system.action_dim, dtype=torch.float64)
    for _ in range(system.horizon):
        x = system.dynamics(x, u)
    np.testing.assert_allclose(x[0].numpy(), state, atol=1e-9)


def test_quadrotor_hovers_at_level_attitude_with_half_weight_thrusts():
    system = make_system("quadrotor2d")
    a = torch.full((1, 2), quadrotor2d.HOVER_ACTION, dtype=torch.float64)
    t = quadrotor2d.thrusts(a)
    np.testing.assert_allclose(t.numpy(), [[0.135, 0.135]], rtol=1e-12)  # m g / 2 each
    x0 = torch.tensor([[0.3, 0.0, 0.7, 0.0, 0.0, 0.0]], dtype=torch.float64)
    x = x0
    for _ in range(system.horizon):
        x = system.dynamics(x, a)
    np.testing.assert_allclose(x.numpy(), x0.numpy(), atol=1e-9)
    # and a thrust imbalance does rotate it
    tilt = system.dynamics(x0, torch.tensor([[0.7, 0.9]], dtype=torch.float64))
    assert tilt[0, 5] > 0


@pytest.mark.parametrize("name", SYSTEM_NAMES)
@pytest.mark.parametrize("sigma", [1.0, 2.5])
def test_noise_std_is_sigma_dt_on_listed_coordinates(name, sigma):
    listed = {"pendulum": [1], "pendubot": [2, 3], "cartpole": [3], "quadrotor2d": [0, 2, 4]}
    env = make_env(name, num_envs=20000, sigma=sigma, seed=3, dtype=torch.float64)
    td = env.reset()
    td["action"] = env.action_spec.rand()
    mean = env.system.dynamics(td["state"], td["action"])
    nxt = env.step(td)["next", "state"]
    eps = nxt - mean
    expected = torch.zeros(env.system.state_dim, dtype=torch.float64)
    expected[listed[name]] = sigma * env.system.dt
    std = eps.std(0)
    # relative standard error of a std estimate from n samples is 1/sqrt(2n) = 0.5%
    np.testing.assert_allclose(std.numpy(), expected.numpy(), rtol=0.03, atol=1e-12)
    np.testing.assert_allclose(eps.mean(0).numpy(), 0.0, atol=4 * sigma * env.system.dt / 100)


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_sigma_zero_is_deterministic(name):
    env_a = make_env(name, num_envs=16, sigma=0.0, seed=1)
    env_b = make_env(name, num_envs=16, sigma=0.0, seed=2)
    td = env_a.reset()
    td["action"] = env_a.action_spec.rand()
    out_a = env_a.step(td.clone())["next", "state"]
    out_b = env_b.step(td.clone())["next", "state"]
    torch.testing.assert_close(out_a, out_b, rtol=0, atol=0)
    torch.testing.assert_close(out_a, env_a.system.dynamics(td["state"], td["action"]))


def test_reward_uses_clipped_action():
    system = make_system("pendubot")
    s = system.sample_initial_state(4, torch.Generator().manual_seed(0))
    a = torch.full((4, 1), 5.0)
    torch.testing.assert_close(system.reward(s, a), system.reward(s, torch.ones(4, 1)))
    torch.testing.assert_close(system.dynamics(s, a), system.dynamics(s, torch.ones(4, 1)))


def test_make_system_errors():
    with pytest.raises(ValueError, match=r"unknown system 'acrobot'.*pendulum"):
        make_system("acrobot")
    with pytest.raises(ValueError, match="sigma must be a finite number >= 0"):
        make_system("pendulum", sigma=-1.0)
    with pytest.raises(ValueError, match="invalid options"):
        make_system("pendulum", terminate=True)


def test_optional_termination():
    system = make_system("pendubot", terminate=True)
    s = torch.tensor([[0.5, 0.0, 0.0, 0.0], [-0.1, 0.0, 0.0, 0.0], [3.2, 0.0, 0.0, 0.0]])
    assert system.is_failure(s).tolist() == [False, True, True]
    quad = make_system("quadrotor2d", terminate=True)
    s = torch.zeros(4, 6)
    s[1, 0] = 2.0
    s[2, 2] = -3.1
    s[3, 4] = math.radians(86)
    assert quad.is_failure(s).tolist() == [False, True, True, True]
    assert not make_system("quadrotor2d").has_termination


@pytest.mark.parametrize(
    "name,angles",
    [("pendulum", (0,)), ("pendubot", (0, 1)), ("cartpole", (2,)), ("quadrotor2d", (4,))],
)
def test_angle_coordinates_of_the_builtins(name, angles):
    system = make_system(name)
    assert system.angle_coordinates == angles
    # a full turn of every angle is the same configuration: zero error about the target
    turn = torch.zeros(system.state_dim, dtype=torch.float64)
    turn[list(angles)] = 2 * math.pi
    x = (system.target_state + turn)[None]
    torch.testing.assert_close(system.state_error(x, system.target_state), torch.zeros_like(x))
    # and the physics agrees: the observation, reward and dynamics are 2 pi-periodic there
    u = system.target_action[None]
    torch.testing.assert_close(system.observe(x), system.observe(system.target_state[None]))
    torch.testing.assert_close(system.reward(x, u), system.reward(system.target_state[None], u))
    # non-angle coordinates are plain differences
    other = next(i for i in range(system.state_dim) if i not in angles)
    y = system.target_state.clone()
    y[other] += 2 * math.pi
    err = system.state_error(y, system.target_state)
    assert err[other].item() == pytest.approx(2 * math.pi)


def test_failure_step_replaces_the_reward_only_where_the_next_state_fails():
    cartpole = make_system("cartpole")  # a termination with a termination reward
    assert cartpole.termination_reward is not None
    next_state = torch.zeros(3, cartpole.state_dim)
    next_state[1, 0] = 10.0  # far off the track: a failure
    reward, failed = cartpole.failure_step(torch.tensor([-1.0, -2.0, -3.0]), next_state)
    assert failed.tolist() == [False, True, False]
    assert reward.tolist() == [-1.0, cartpole.termination_reward, -3.0]
    pendulum = make_system("pendulum")  # no termination: nothing changes
    reward, failed = pendulum.failure_step(torch.tensor([-1.0]), torch.full((1, 2), 10.0))
    assert reward.tolist() == [-1.0] and failed.tolist() == [False]


def _discounted_return(system, policy, state):
    """The training problem's discounted return (episodes end at the first failure)."""
    total = torch.zeros(state.shape[0], dtype=state.dtype)
    alive = torch.ones(state.shape[0], dtype=torch.bool)
    for t in range(system.horizon):
        action = policy(state)
        nxt = system.dynamics(state, action)
        reward, failed = system.failure_step(system.reward(state, action), nxt)
        total += alive * system.gamma**t * reward
        alive &= ~failed
        state = nxt
    return total


def test_drone_failure_is_free_without_a_failure_reward():
    """With costs only, a failure that ends the episode ends the costs: spinning the drone over
    (full differential thrust, about 19 steps to 85 degrees) scores better in the training
    problem than the LQR hover, which a failure reward of -1 reverses."""
    from tensordict import TensorDict

    from sdec_trl.baselines.controllers import make_controller

    starts = make_system("quadrotor2d").sample_initial_state(64, torch.Generator().manual_seed(3))
    spin = torch.tensor([-1.0, 1.0])

    def spin_over(s):
        return spin.expand(s.shape[0], 2)

    free = make_system("quadrotor2d", terminate=True)
    controller = make_controller("lqr", make_system("quadrotor2d"))

    def lqr(s):
        return controller(TensorDict({"state": s}, batch_size=[s.shape[0]]))["action"]

    hover = _discounted_return(free, lqr, starts.clone()).mean()
    crash = _discounted_return(free, spin_over, starts.clone()).mean()
    assert crash > hover  # the fault: failing is the better plan
    priced = make_system("quadrotor2d", terminate=True, failure_reward=-1.0)
    assert priced.termination_reward == -1.0
    assert _discounted_return(priced, spin_over, starts.clone()).mean() < hover - 0.5
    torch.testing.assert_close(_discounted_return(priced, lqr, starts.clone()).mean(), hover)


@pytest.mark.parametrize("name", ["pendubot", "quadrotor2d"])
def test_failure_reward_needs_termination(name):
    with pytest.raises(ValueError, match=r"failure_reward=-1\.0 needs terminate=True"):
        make_system(name, failure_reward=-1.0)
    with pytest.raises(ValueError, match="exceeds reward_max"):
        make_system(name, terminate=True, failure_reward=1.0)


def test_drone_training_cost_is_the_lqr_weights_and_gives_the_action_a_price_at_the_hover():
    """Finding 17: near the hover the drone's reward barely depends on the action (one step of
    any thrust, then LQR, costs within 1e-3 of the best), so no fitted critic can rank the
    actions there; training_cost = c adds c x the LQR's own extra weights, and the same
    comparison then spans more than 0.1."""
    from tensordict import TensorDict

    from sdec_trl.baselines.controllers import DEFAULT_OPTIONS, make_controller

    weights = DEFAULT_OPTIONS["quadrotor2d"]["lqr"]  # one set of weights, not two
    assert weights["state_cost"] == list(quadrotor2d.REGULARISING_STATE_COST)
    assert weights["action_cost"] == quadrotor2d.REGULARISING_ACTION_COST
    plain, shaped = make_system("quadrotor2d"), make_system("quadrotor2d", training_cost=300.0)
    gen = torch.Generator().manual_seed(0)
    x = plain.sample_initial_state(256, gen, dtype=torch.float64) + torch.randn(
        256, 6, generator=gen, dtype=torch.float64
    )
    x[:, 4] += 2 * math.pi  # the attitude's error is wrapped
    u = 2 * torch.rand(256, 2, generator=gen, dtype=torch.float64) - 1
    e = x - plain.target_state
    e[:, 4] = torch.remainder(e[:, 4] + math.pi, 2 * math.pi) - math.pi  # the shortest way round
    extra = (e**2 * torch.tensor(weights["state_cost"], dtype=torch.float64)).sum(-1)
    extra += weights["action_cost"] * ((u - plain.target_action) ** 2).sum(-1)
    torch.testing.assert_close(shaped.reward(x, u), plain.reward(x, u) - 300.0 * extra)
    hover_x, hover_u = plain.target_state[None], plain.target_action[None]
    assert float(shaped.reward(hover_x, hover_u)) == 0.0  # still a cost, zero at the goal
    controller = make_controller("lqr", plain)

    def lqr(s):
        return controller(TensorDict({"state": s}, batch_size=[s.shape[0]]))["action"]

    levels = torch.tensor([-1.0, -0.5, 0.0, 0.5, float(hover_u[0, 0]), 1.0], dtype=torch.float64)
    grid = torch.cartesian_prod(levels, levels)  # with the hover thrust (0.8, 0.8) at index 28
    at_hover = hover_x.expand(len(grid), 6)
    spans = []
    for system in (plain, shaped):  # Q(hover, a) = r + gamma V_LQR(f(hover, a)) over the grid
        q = system.reward(at_hover, grid) + system.gamma * _discounted_return(
            system, lqr, system.dynamics(at_hover, grid)
        )
        spans.append(float(q.max() - q.min()))
    assert int(q.argmax()) == 28  # with the cost, the hover thrust is the best first action
    assert spans[0] < 1e-3 < 0.1 < spans[1]


def test_drone_near_failure_region_and_bad_training_options():
    near = make_system("quadrotor2d", terminate=True, failure_region="near")
    authors = make_system("quadrotor2d", terminate=True)
    hover = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0]

    def at(**changes):
        x = list(hover)
        for i, v in changes.items():
            x[int(i[1:])] = v
        return torch.tensor([x])

    inside = [at(c0=0.49), at(c2=0.01), at(c4=0.78), at(c5=-9.9)]
    outside = [at(c0=-0.5), at(c2=1.0), at(c4=-math.radians(45.0)), at(c5=10.0)]
    assert not any(bool(near.is_failure(x)) for x in inside)
    assert all(bool(near.is_failure(x)) for x in outside)
    assert not any(bool(authors.is_failure(x)) for x in outside)  # the authors' region is wider
    with pytest.raises(ValueError, match="failure_region='near' needs terminate=True"):
        make_system("quadrotor2d", failure_region="near")
    with pytest.raises(ValueError, match="failure_region must be one of"):
        make_system("quadrotor2d", terminate=True, failure_region="tight")
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="training_cost must be a finite float >= 0"):
            make_system("quadrotor2d", training_cost=bad)
