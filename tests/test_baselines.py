"""Model-based baselines: LQR, box-constrained iLQR (open loop and MPC), energy-based control.

The mathematics is checked against independent references: the Riccati solution of
``scipy.linalg.solve_discrete_are``, the value function ``x0^T P x0`` against the closed-loop
cost, a finite-horizon Riccati recursion written here, finite differences of the dynamics and
the cost, and ``scipy.optimize`` on box QPs.
"""

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector

from sdec_trl import ControlSystem, make_env, make_system
from sdec_trl.baselines import (
    CONTROLLERS,
    ILQR,
    OpenLoopILQR,
    RecedingHorizonILQR,
    linear_quadratic_model,
    make_controller,
    solve_dare,
)
from sdec_trl.baselines.box_qp import box_qp
from sdec_trl.baselines.expansion import expand_cost, linearize_dynamics
from sdec_trl.evaluation import evaluate_policy

from .conftest import SYSTEM_NAMES

F64 = torch.float64


# ---------------------------------------------------------------------- a linear-quadratic system
def lq_problem(seed=0, n=3, m=2):
    """A random unstable linear system with a positive definite quadratic cost and cross term."""
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(n, dtype=F64) + 0.15 * torch.randn(n, n, generator=g, dtype=F64)
    B = 0.3 * torch.randn(n, m, generator=g, dtype=F64)
    L = torch.randn(n, n, generator=g, dtype=F64)
    Q = 0.5 * L @ L.T + 0.1 * torch.eye(n, dtype=F64)
    L = torch.randn(m, m, generator=g, dtype=F64)
    R = 0.3 * L @ L.T + 0.2 * torch.eye(m, dtype=F64)
    N = 0.05 * torch.randn(n, m, generator=g, dtype=F64)
    assert torch.linalg.eigvals(A).abs().max() > 1  # open loop unstable: the test has teeth
    return A, B, Q, R, N


def lq_system(A, B, Q, R, N, horizon=300, bound=1e3):
    n, m = B.shape

    def f(s, a):
        return s @ A.T.to(s) + a @ B.T.to(s)

    def r(s, a):
        quad = (s @ Q.to(s) * s).sum(-1) + (a @ R.to(s) * a).sum(-1)
        return -(quad + 2.0 * (s @ N.to(s) * a).sum(-1))

    return ControlSystem(
        name="lq",
        state_dim=n,
        action_dim=m,
        dynamics=f,
        reward=r,
        sample_initial_state=lambda b, gen: (
            torch.rand(b, n, generator=gen, device=gen.device) - 0.5
        ),
        action_low=[-bound] * m,
        action_high=[bound] * m,
        noise_std=[0.0] * n,
        horizon=horizon,
        dt=0.1,
        target_state=[0.0] * n,
        target_action=[0.0] * m,
    )


def finite_horizon_lqr(A, B, Q, R, N, P_T, T):
    """The time-varying LQR of ``sum e'Qe + 2e'Nv + v'Rv + e_T' P_T e_T`` by the Riccati recursion."""
    P, gains = P_T, []
    for _ in range(T):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
        P = Q + A.T @ P @ A - (A.T @ P @ B + N) @ K
        gains.append(K)
    return P, gains[::-1]


# ---------------------------------------------------------------------- LQR
def test_dare_matches_scipy_batched_with_cross_term():
    problems = [lq_problem(seed) for seed in range(4)]
    A, B, Q, R, N = (torch.stack(x) for x in zip(*problems))
    P = solve_dare(A, B, Q, R, N)
    for i in range(4):
        ref = scipy.linalg.solve_discrete_are(
            A[i].numpy(), B[i].numpy(), Q[i].numpy(), R[i].numpy(), s=N[i].numpy()
        )
        np.testing.assert_allclose(P[i].numpy(), ref, rtol=1e-9, atol=1e-10)


def test_dare_errors_on_singular_action_weight_and_undetectable_mode():
    A, B, Q, R, _ = lq_problem()
    with pytest.raises(ValueError, match=r"R .* must be positive definite"):
        solve_dare(A, B, Q, torch.zeros_like(R))
    # an unstable mode the input cannot reach and the cost does not see: no stabilising solution
    A2 = torch.diag(torch.tensor([1.2, 0.5], dtype=F64))
    B2 = torch.tensor([[0.0], [1.0]], dtype=F64)
    with pytest.raises(ValueError, match="no stabilising solution"):
        solve_dare(A2, B2, torch.diag(torch.tensor([0.0, 1.0], dtype=F64)), torch.eye(1, dtype=F64))


def test_lqr_of_a_linear_quadratic_system_is_the_riccati_solution():
    A, B, Q, R, N = lq_problem()
    model = linear_quadratic_model(lq_system(A, B, Q, R, N))
    # the autograd expansion recovers the exact model
    torch.testing.assert_close(model.A, A)
    torch.testing.assert_close(model.B, B)
    torch.testing.assert_close(model.Q, Q)
    torch.testing.assert_close(model.R, R)
    torch.testing.assert_close(model.N, N)
    P = scipy.linalg.solve_discrete_are(A.numpy(), B.numpy(), Q.numpy(), R.numpy(), s=N.numpy())
    K = np.linalg.solve(
        R.numpy() + B.numpy().T @ P @ B.numpy(), B.numpy().T @ P @ A.numpy() + N.numpy().T
    )
    np.testing.assert_allclose(model.P.numpy(), P, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(model.K.numpy(), K, rtol=1e-8, atol=1e-10)


def test_lqr_closed_loop_cost_is_the_value_function():
    A, B, Q, R, N = lq_problem()
    system = lq_system(A, B, Q, R, N, horizon=400)
    policy = make_controller("lqr", system)
    assert isinstance(policy, TensorDictModule)
    assert policy.in_keys == ["state"] and policy.out_keys == ["action"]
    env = make_env(system, num_envs=8, seed=0, dtype=F64)
    x0 = torch.randn(8, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    td = env.reset(env.reset().set("state", x0), set_state=True)
    rollout = env.rollout(400, policy, tensordict=td, auto_reset=False)
    returns = rollout["next", "reward"][..., 0].sum(1)
    value = torch.einsum("bi,ij,bj->b", x0, policy.model.P, x0)
    # the closed loop decays fast: 400 steps is the infinite horizon to 1e-9
    torch.testing.assert_close(-returns, value, rtol=1e-8, atol=1e-10)
    # and the gain is the optimum: a perturbed gain costs more from every start
    worse = make_controller("lqr", system)
    worse.module.gain.mul_(1.05)
    returns_worse = env.rollout(400, worse, tensordict=td.clone(), auto_reset=False)[
        "next", "reward"
    ][..., 0].sum(1)
    assert bool((returns_worse < returns).all())


def test_lqr_wraps_angles_and_clips_to_the_box():
    pendulum = make_system("pendulum")
    policy = make_controller("lqr", pendulum)
    K = policy.model.K
    # theta = 2 pi - 0.05 is 0.05 rad before upright: the same action as theta = -0.05
    states = torch.tensor([[2 * math.pi - 0.05, 0.1], [-0.05, 0.1], [3.0, 0.0]], dtype=F64)
    actions = policy(TensorDict({"state": states}, [3]))["action"]
    torch.testing.assert_close(actions[0], actions[1])
    torch.testing.assert_close(actions[1], torch.clamp(-(K @ states[1]), -2, 2))
    assert actions[2].item() == pytest.approx(-2.0)  # saturated far from upright
    assert actions.dtype == F64
    out32 = policy(TensorDict({"state": states.float()}, [3]))["action"]
    assert out32.dtype == torch.float32


@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_lqr_stabilises_every_builtin_target_locally(name):
    system = make_system(name)
    policy = make_controller("lqr", system)
    model = policy.model
    assert torch.linalg.eigvals(model.A - model.B @ model.K).abs().max() < 1
    # from a small perturbation of the target the closed loop converges back, noiseless
    x = system.target_state.to(F64) + 1e-3 * torch.ones(system.state_dim, dtype=F64)
    x = x[None]
    for _ in range(system.horizon * 3):
        x = system.dynamics(x, policy(TensorDict({"state": x}, [1]))["action"])
    err = system.state_error(x, system.target_state)
    assert err.abs().max() < 1e-4


# ---------------------------------------------------------------------- expansions
@pytest.mark.parametrize("name", SYSTEM_NAMES)
def test_jacobians_and_cost_hessian_match_finite_differences(name):
    system = make_system(name)
    gen = torch.Generator().manual_seed(0)
    x = system.sample_initial_state(4, gen, dtype=F64)
    low, high = system.action_low, system.action_high
    u = low + (high - low) * (
        0.2 + 0.6 * torch.rand(4, system.action_dim, generator=gen, dtype=F64)
    )
    A, B = linearize_dynamics(system, x, u)
    cost = expand_cost(system, x, u)
    eps = 1e-6

    def fd(fn, z, width):
        cols = []
        for i in range(width):
            dz = torch.zeros(width, dtype=F64)
            dz[i] = eps
            cols.append((fn(z + dz) - fn(z - dz)) / (2 * eps))
        return torch.stack(cols, -1)

    A_fd = fd(lambda xx: system.dynamics(xx, u), x, system.state_dim)
    B_fd = fd(lambda uu: system.dynamics(x, uu), u, system.action_dim)
    torch.testing.assert_close(A, A_fd, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(B, B_fd, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cost.c, -system.reward(x, u))
    gx = fd(lambda xx: -system.reward(xx, u), x, system.state_dim)
    torch.testing.assert_close(cost.c_x, gx, rtol=1e-5, atol=1e-6)
    hxx = fd(lambda xx: expand_cost(system, xx, u).c_x, x, system.state_dim)
    hux = fd(lambda xx: expand_cost(system, xx, u).c_u, x, system.state_dim)
    torch.testing.assert_close(cost.c_xx, hxx, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cost.c_ux, hux, rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------------- box QP
@pytest.mark.parametrize("m", [1, 2, 3])
def test_box_qp_matches_scipy(m):
    g = torch.Generator().manual_seed(m)
    b = 40
    L = torch.randn(b, m, m, generator=g, dtype=F64)
    H = L @ L.transpose(-1, -2) + 0.1 * torch.eye(m, dtype=F64)
    q = 3.0 * torch.randn(b, m, generator=g, dtype=F64)
    lo = -2.0 * torch.rand(b, m, generator=g, dtype=F64)
    hi = 2.0 * torch.rand(b, m, generator=g, dtype=F64)
    x, free = box_qp(H, q, lo, hi)
    assert bool(((x >= lo) & (x <= hi)).all())
    active = 0
    for i in range(b):
        Hi, qi = H[i].numpy(), q[i].numpy()
        ref = scipy.optimize.minimize(
            lambda z, Hi=Hi, qi=qi: 0.5 * z @ Hi @ z + qi @ z,
            np.zeros(m),
            jac=lambda z, Hi=Hi, qi=qi: Hi @ z + qi,
            bounds=scipy.optimize.Bounds(lo[i].numpy(), hi[i].numpy()),
            method="L-BFGS-B",
            options={"ftol": 1e-15, "gtol": 1e-12},
        )
        np.testing.assert_allclose(x[i].numpy(), ref.x, atol=1e-6)
        at_bound = np.isclose(ref.x, lo[i].numpy()) | np.isclose(ref.x, hi[i].numpy())
        np.testing.assert_array_equal(free[i].numpy(), ~at_bound)
        active += int(at_bound.any())
    assert 0 < active < b  # both interior and constrained solutions were tested


# ---------------------------------------------------------------------- iLQR
def test_ilqr_on_linear_quadratic_converges_to_lqr_in_one_iteration():
    A, B, Q, R, N = lq_problem()
    system = lq_system(A, B, Q, R, N)
    model = linear_quadratic_model(system)
    T = 25
    x0 = torch.randn(5, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    # with the infinite-horizon cost-to-go as terminal cost, the optimum is the stationary LQR
    planner = ILQR(system, T, terminal_weight=model.P, mu_init=0.0)
    sol = planner.solve(x0, max_iter=1)
    x = x0
    for t in range(T):
        u = -x @ model.K.T
        torch.testing.assert_close(sol.actions[:, t], u, rtol=1e-7, atol=1e-9)
        torch.testing.assert_close(
            sol.gains[:, t], -model.K.expand(5, -1, -1), rtol=1e-7, atol=1e-9
        )
        x = x @ A.T + u @ B.T
    value = torch.einsum("bi,ij,bj->b", x0, model.P, x0)
    torch.testing.assert_close(sol.cost, value, rtol=1e-9, atol=1e-10)
    # a second iteration cannot improve: the first one was exact
    again = planner.solve(x0, sol.actions, max_iter=1)
    torch.testing.assert_close(again.cost, sol.cost, rtol=1e-10, atol=1e-12)
    assert bool(again.converged.all())


def test_ilqr_without_terminal_cost_matches_the_finite_horizon_riccati_recursion():
    A, B, Q, R, N = lq_problem(seed=3)
    system = lq_system(A, B, Q, R, N)
    T = 15
    x0 = torch.randn(4, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    sol = ILQR(system, T, mu_init=0.0).solve(x0, max_iter=1)
    P0, gains = finite_horizon_lqr(*(t.numpy() for t in (A, B, Q, R, N)), np.zeros((3, 3)), T)
    np.testing.assert_allclose(sol.gains[0].numpy(), -np.stack(gains), rtol=1e-7, atol=1e-9)
    value = np.einsum("bi,ij,bj->b", x0.numpy(), P0, x0.numpy())
    np.testing.assert_allclose(sol.cost.numpy(), value, rtol=1e-9)


def test_ilqr_swings_the_pendulum_up_within_bounds_and_holds_it():
    pendulum = make_system("pendulum")
    x0 = torch.tensor([[math.pi, 0.0]], dtype=F64)  # hanging down, at rest
    # a cold full-horizon iLQR from the constant zero plan stalls in a local minimum here (the
    # wrapped angle cost is discontinuous at the bottom); the multi-start with the closed loop of
    # the receding-horizon planner on the model finds the swing-up
    mpc = RecedingHorizonILQR(ILQR(pendulum, horizon=30, max_iter=20), iterations=2)
    planner = ILQR(pendulum, horizon=100, max_iter=30, initial_policy=[None, mpc])
    policy = TensorDictModule(
        OpenLoopILQR(planner), in_keys=["state", "episode_step"], out_keys=["action"]
    )
    sol = planner.solve(x0)
    assert bool(((sol.actions >= -2.0) & (sol.actions <= 2.0)).all())
    assert bool((sol.actions.abs() == 2.0).any())  # the bounds are active: box-DDP matters
    theta = pendulum.state_error(sol.states[0], pendulum.target_state)[:, 0]
    assert theta[-20:].abs().max() < 0.05  # upright over the last second
    assert sol.states[0, -20:, 1].abs().max() < 0.1
    # iLQR refines its initial guess: never worse than the guess's own cost
    _, guess_cost = planner.rollout(x0, planner.cold_start(x0, planner.initial_policies[1]))
    assert float(sol.cost) <= float(guess_cost) + 1e-9
    # the plan's cost is the negative noise-free return of replaying it in the env
    env = make_env(pendulum, num_envs=1, seed=0, dtype=F64)
    td = env.reset(env.reset().set("state", x0), set_state=True)
    rollout = env.rollout(100, policy, tensordict=td, auto_reset=False)
    torch.testing.assert_close(rollout["action"][0], sol.actions[0], rtol=1e-6, atol=1e-8)
    ret = rollout["next", "reward"].sum()
    assert float(-ret) == pytest.approx(float(sol.cost), rel=1e-6)
    assert float(-ret) < 400  # a real swing-up (staying down costs about 100 pi^2 = 987)


def test_ilqr_cost_counts_termination_like_the_env():
    cartpole = make_system("cartpole")
    planner = ILQR(cartpole, horizon=200)
    x0 = cartpole.sample_initial_state(3, torch.Generator().manual_seed(0), dtype=F64)
    push = torch.ones(3, 200, 1, dtype=F64)  # leaves the track before the horizon
    _, cost = planner.rollout(x0, push)
    env = make_env(cartpole, num_envs=3, seed=0, dtype=F64)
    td = env.reset(env.reset().set("state", x0), set_state=True)
    ret = torch.zeros(3, dtype=F64)
    alive = torch.ones(3, dtype=torch.bool)
    for _ in range(200):  # the evaluation protocol's return: stops at the first done
        td["action"] = torch.ones(3, 1, dtype=F64)
        nxt = env.step(td)["next"]
        ret += nxt["reward"][:, 0] * alive
        alive &= ~nxt["done"][:, 0]
        td = nxt.clone()
    assert not bool(alive.any())  # every episode ended on the track limit
    torch.testing.assert_close(-cost, ret, rtol=1e-9, atol=1e-9)


def test_open_loop_policy_plans_at_reset_only_and_replays():
    pendubot = make_system("pendubot")
    module = OpenLoopILQR(ILQR(pendubot, horizon=10, max_iter=3))
    calls = []
    solve = module.planner.solve
    module.planner.solve = lambda x0, **kw: calls.append(x0.shape[0]) or solve(x0, **kw)
    state = pendubot.sample_initial_state(4, torch.Generator().manual_seed(0))
    step = torch.zeros(4, 1, dtype=torch.int64)
    first = module(state, step)
    plan = module.plan.clone()
    torch.testing.assert_close(first, plan[:, 0].float())
    # open loop: the replayed action ignores the state
    other = module(torch.zeros_like(state), step + 3)
    torch.testing.assert_close(other, plan[:, 3].float())
    assert calls == [4]
    # a partial reset re-plans only the restarted rows
    step = torch.tensor([[5], [0], [5], [0]])
    module(state, step)
    assert calls == [4, 2]
    torch.testing.assert_close(module.plan[[0, 2]], plan[[0, 2]])
    with pytest.raises(ValueError, match="episode_step == 0"):
        OpenLoopILQR(ILQR(pendubot, horizon=10))(state, torch.ones(4, 1, dtype=torch.int64))


@pytest.mark.parametrize("replan_every", [1, 3])
def test_mpc_on_linear_quadratic_is_the_lqr_feedback(replan_every):
    A, B, Q, R, N = lq_problem()
    system = lq_system(A, B, Q, R, N, horizon=30)
    sigma_system = ControlSystem(  # the same system with noise: MPC must react to it
        name="lq-noisy",
        state_dim=3,
        action_dim=2,
        dynamics=system._dynamics,
        reward=system._reward,
        sample_initial_state=system._sample_initial_state,
        action_low=[-1e3] * 2,
        action_high=[1e3] * 2,
        noise_std=[0.05] * 3,
        horizon=30,
        dt=0.1,
        target_state=[0.0] * 3,
        target_action=[0.0] * 2,
    )
    policy = make_controller(
        "ilqr-mpc",
        sigma_system,
        horizon=8,
        replan_every=replan_every,
        iterations=1,
        initial_iterations=1,
        mu_init=0.0,
    )
    assert policy.in_keys == ["state", "episode_step"]
    K = policy.module.planner.terminal_weight  # P of the LQR
    model = linear_quadratic_model(sigma_system)
    torch.testing.assert_close(K, model.P)
    env = make_env(sigma_system, num_envs=4, seed=0, dtype=F64)
    rollout = env.rollout(30, policy)
    actions = rollout["action"]
    torch.testing.assert_close(actions, -rollout["state"] @ model.K.T, rtol=1e-6, atol=1e-8)
    assert policy.module.plan_step.tolist() == [30 - 1 - (29 % replan_every)] * 4


def test_mpc_warm_start_shifts_the_plan_and_respects_bounds():
    pendulum = make_system("pendulum")
    policy = make_controller(
        "ilqr-mpc", pendulum, horizon=30, initial_iterations=30, terminal_cost=True
    )
    module = policy.module
    env = make_env(pendulum, num_envs=3, seed=1)
    td = env.reset()
    td = policy(td)
    planned = module.actions.clone()
    gains, states = module.gains.clone(), module.states.clone()
    ubar, xbar, K = module._shifted(torch.arange(3), torch.ones(3, dtype=torch.int64))
    torch.testing.assert_close(ubar[:, :-1], planned[:, 1:])
    torch.testing.assert_close(xbar[:, :-1], states[:, 1:-1])
    torch.testing.assert_close(K[:, :-1], gains[:, 1:])
    # beyond the old plan: the LQR about the target
    torch.testing.assert_close(K[:, -1], -module.terminal_gain.expand(3, -1, -1).to(K))
    # from the state the old plan predicted, the warm start reproduces the old plan
    guess = module._warm_start(torch.arange(3), torch.ones(3, dtype=torch.int64), states[:, 1])
    torch.testing.assert_close(guess[:, :-1], planned[:, 1:])
    _, td = env.step_and_maybe_reset(td)
    rollout = env.rollout(60, policy, tensordict=td, auto_reset=False)
    assert bool((rollout["action"].abs() <= 2.0).all())


# ---------------------------------------------------------------------- energy-based controllers
def upright_error(system, states):
    return system.state_error(states, system.target_state).abs()


def test_energy_pendulum_swings_up_and_holds_from_the_start_distribution():
    pendulum = make_system("pendulum")
    policy = make_controller("energy", pendulum)
    result = evaluate_policy(policy, pendulum, num_episodes=50)
    assert result.mean > -200  # the zero policy scores about -1200
    env = make_env(pendulum, num_envs=50, seed=0)
    rollout = env.rollout(200, policy)
    assert upright_error(pendulum, rollout["next", "state"][:, -20:]).max() < 0.02
    assert bool((rollout["action"].abs() <= 2.0).all())


def with_horizon(system, horizon):
    """The same system with a longer episode."""
    return ControlSystem(
        name=system.name,
        state_dim=system.state_dim,
        action_dim=system.action_dim,
        dynamics=system._dynamics,
        reward=system._reward,
        sample_initial_state=system._sample_initial_state,
        action_low=system.action_low,
        action_high=system.action_high,
        noise_std=system.noise_std,
        horizon=horizon,
        dt=system.dt,
        termination=system._termination,
        termination_reward=system.termination_reward,
        target_state=system.target_state,
        target_action=system.target_action,
        angle_coordinates=system.angle_coordinates,
    )


def test_energy_cartpole_swings_up_and_holds_from_the_start_distribution():
    cartpole = make_system("cartpole")
    policy = make_controller("energy", cartpole)
    # on the protocol's 200 steps (4 s): never leaves the track; the zero policy scores about
    # -1450 and the LQR alone -1030
    result = evaluate_policy(policy, cartpole, num_episodes=50)
    assert result.episode_length == 200 and result.mean > -750
    # over 20 s it stays on the track from every start, and swings up and holds from some: the
    # weak cart (0.4 N) cannot remove the energy of a whirling pole (see the module docstring)
    long = with_horizon(cartpole, 1000)
    env = make_env(long, num_envs=50, seed=0)
    rollout = env.rollout(1000, policy)
    assert rollout.shape == (50, 1000)
    err = upright_error(cartpole, rollout["next", "state"][:, -50:])[..., 2].amax(1)
    assert int((err < 0.02).sum()) >= 5
    caught = policy.module.caught(rollout["next", "state"][:, -50:])
    assert bool(caught[err < 0.02].all())  # held by the LQR catch


@pytest.mark.parametrize("sigma,threshold", [(0.0, -6.0), (1.0, -15.0)])
def test_energy_pendubot_balances(sigma, threshold):
    pendubot = make_system("pendubot", sigma)
    policy = make_controller("energy", pendubot)
    result = evaluate_policy(policy, pendubot, num_episodes=50)
    assert result.mean > threshold  # LQR alone, saturated, loses a third of the episodes (< -1e4)
    # link 1 is balanced upright in every episode and never leaves [0, pi] (the optional
    # training termination); the reward weighs link 2 by 0.01 only, and the law lets it swing
    strict = make_system("pendubot", sigma, terminate=True)
    env = make_env(strict, num_envs=50, seed=0)
    rollout = env.rollout(200, policy)
    assert rollout.shape == (50, 200)
    assert not bool(rollout["next", "terminated"].any())
    assert upright_error(strict, rollout["next", "state"][:, -20:])[..., 0].max() < 0.15


def test_energy_pendubot_law_decreases_its_lyapunov_function():
    """Fantoni et al.: dV/dt = -k_V q1_dot^2 while the torque is not saturated."""
    from sdec_trl.baselines import PendubotEnergyControl
    from sdec_trl.systems import pendubot as pb

    law = PendubotEnergyControl()
    x = torch.tensor([[1.2, 0.3, 0.4, -0.2], [1.9, -0.2, -0.3, 0.5]], dtype=F64)
    tau = law(x) * pb.TORQUE_SCALE
    assert bool((law(x).abs() < 1).all())  # not saturated

    def lyapunov(state):
        energy = pb.mechanical_energy(state) - (pb.D4 + pb.D5) * pb.GRAVITY
        q1 = state[:, 0] - math.pi / 2
        return 0.5 * (
            law.k_energy * energy**2 + law.k_inertia * state[:, 2] ** 2 + law.k_position * q1**2
        )

    h = 1e-6
    xdot = pb._derivative(x, tau[:, 0])
    vdot = (lyapunov(x + h * xdot) - lyapunov(x - h * xdot)) / (2 * h)
    torch.testing.assert_close(vdot, -law.k_velocity * x[:, 2] ** 2, rtol=1e-5, atol=1e-8)


def test_quadrotor_hover_controller_hovers():
    quad = make_system("quadrotor2d")
    policy = make_controller("energy", quad)
    result = evaluate_policy(policy, quad, num_episodes=50)
    assert result.mean > -0.4  # doing nothing loses height: about -1e2
    env = make_env(quad, num_envs=50, seed=0)
    rollout = env.rollout(500, policy)  # 4 s
    final = rollout["next", "state"][:, -1]
    assert final[:, 0].abs().max() < 0.01 and (final[:, 2] - 0.5).abs().max() < 0.01
    assert bool((rollout["action"].abs() <= 1.0).all())


# ---------------------------------------------------------------------- TorchRL plumbing
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_controller_runs_in_a_collector_and_the_evaluation_protocol(name):
    # the dynamic programming grids 2-D states: the pendulum; the others: the pendubot
    pendubot = make_system("pendulum" if name == "dp" else "pendubot", sigma=1.0)
    options = {"lqr": {}, "energy": {}}
    options["ilqr"] = {"horizon": 20, "max_iter": 2, "initial_guess": "target"}
    options["ilqr-mpc"] = {"horizon": 5, "iterations": 1, "initial_iterations": 2}
    options["cem-mpc"] = {"horizon": 5, "samples": 8, "iterations": 1, "elites": 2}
    options["dp"] = {"grid": (21, 21), "actions": 5, "horizon": 20}
    policy = make_controller(name, pendubot, **options[name])
    collector = Collector(
        make_env(pendubot, num_envs=3, seed=0),
        policy,
        frames_per_batch=3 * 10,
        total_frames=3 * 20,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert batches[0]["action"].shape == (3, 10, 1)
    assert bool((batches[1]["action"].abs() <= pendubot.action_high).all())
    fresh = make_controller(name, pendubot, **options[name])
    result = evaluate_policy(fresh, pendubot, num_episodes=3, max_steps=20)
    assert result.num_episodes == 3 and math.isfinite(result.mean)


# ---------------------------------------------------------------------- bad input
def test_unknown_controller_and_options_are_clear_errors():
    pendulum = make_system("pendulum")
    with pytest.raises(
        ValueError,
        match=r"unknown controller 'pid'.*'cem-mpc', 'dp', 'energy', 'ilqr', 'ilqr-mpc', 'lqr'",
    ):
        make_controller("pid", pendulum)
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['horizn'\] for controller 'ilqr'"):
        make_controller("ilqr", pendulum, horizn=10)
    with pytest.raises(
        ValueError, match=r"unknown option\(s\) \['gains'\] for controller 'energy'"
    ):
        make_controller("energy", pendulum, gains=1.0)
    with pytest.raises(ValueError, match=r"system must be a sdec_trl\.ControlSystem"):
        make_controller("lqr", "pendulum")
    with pytest.raises(ValueError, match="unknown system 'acrobot'"):
        make_system("acrobot")  # what the CLI calls with --system
    with pytest.raises(ValueError, match="initial_guess must be one of"):
        make_controller("ilqr", pendulum, initial_guess="random")


@pytest.mark.parametrize("name", ["ilqr", "ilqr-mpc"])
@pytest.mark.parametrize("horizon", [0, -3, 2.5, True])
def test_horizon_below_one_is_a_clear_error(name, horizon):
    with pytest.raises(ValueError, match=r"horizon must be an integer >= 1"):
        make_controller(name, make_system("pendulum"), horizon=horizon)
    with pytest.raises(ValueError, match=r"horizon must be an integer >= 1"):
        ILQR(make_system("pendulum"), horizon)


def test_other_bad_planner_options():
    pendulum = make_system("pendulum")
    with pytest.raises(ValueError, match="replan_every must be an integer >= 1"):
        make_controller("ilqr-mpc", pendulum, replan_every=0)
    with pytest.raises(ValueError, match=r"replan_every \(50\) must not exceed the MPC horizon"):
        make_controller("ilqr-mpc", pendulum, horizon=10, replan_every=50)
    with pytest.raises(ValueError, match="max_iter must be an integer >= 0"):
        ILQR(pendulum, 10, max_iter=-1)
    with pytest.raises(ValueError, match=r"terminal_weight must be a finite \[2, 2\] matrix"):
        ILQR(pendulum, 10, terminal_weight=torch.eye(3))
    with pytest.raises(ValueError, match="catch_level must be a finite number > 0"):
        make_controller("energy", pendulum, catch_level=0.0)
    with pytest.raises(ValueError, match="k_inertia / k_energy must exceed"):
        make_controller("energy", make_system("pendubot"), k_inertia=0.001)
    with pytest.raises(ValueError, match=r"state_cost must be a non-negative number or 2"):
        make_controller("lqr", pendulum, state_cost=[1.0, -1.0])


def no_target_system(**over):
    kw = dict(
        name="mass",
        state_dim=2,
        action_dim=1,
        dynamics=lambda s, a: torch.stack(
            [s[..., 0] + 0.1 * s[..., 1], s[..., 1] + 0.1 * a[..., 0]], -1
        ),
        reward=lambda s, a: -(s**2).sum(-1) - 0.01 * a[..., 0] ** 2,
        sample_initial_state=lambda b, g: torch.rand(b, 2, generator=g, device=g.device),
        action_low=[-1.0],
        action_high=[1.0],
        noise_std=[0.0, 0.0],
        horizon=20,
        dt=0.1,
    )
    kw.update(over)
    return ControlSystem(**kw)


def test_missing_target_equilibrium_is_a_clear_error_where_needed():
    system = no_target_system()
    with pytest.raises(
        ValueError, match=r"controller 'lqr' needs a target equilibrium.*'mass' has none"
    ):
        make_controller("lqr", system)
    with pytest.raises(
        ValueError, match=r"the LQR model needs a target equilibrium.*'mass' has none"
    ):
        linear_quadratic_model(system)
    with pytest.raises(
        ValueError,
        match=r"controller .ilqr-mpc \(with terminal_cost or replan_with_lqr\). needs a target",
    ):
        make_controller("ilqr-mpc", system)
    from sdec_trl.baselines.ilqr import ILQR
    from sdec_trl.baselines.koopman_mpc import fit_quadratic_cost

    with pytest.raises(ValueError, match=r"fit_quadratic_cost .* needs a target equilibrium"):
        fit_quadratic_cost(system, torch.zeros(4, system.state_dim), torch.zeros(4, 1))
    with pytest.raises(ValueError, match=r"terminal_weight needs a target equilibrium"):
        ILQR(system, horizon=5, terminal_weight=torch.eye(system.state_dim))
    with pytest.raises(ValueError, match=r"energy-based controller has no law for system 'mass'"):
        make_controller("energy", system)
    # planners that need no target work: open-loop iLQR, and MPC without the terminal cost
    make_controller("ilqr", system, max_iter=2)
    policy = make_controller(
        "ilqr-mpc", system, terminal_cost=False, replan_with_lqr=False, horizon=5
    )
    result = evaluate_policy(policy, system, num_episodes=4)
    assert math.isfinite(result.mean)


def test_lqr_with_degenerate_reward_needs_weights():
    with pytest.raises(ValueError, match=r"LQR about the target of system 'cartpole' failed: R"):
        make_controller("lqr", make_system("cartpole"), state_cost=None, action_cost=None)
    with pytest.raises(ValueError, match=r"no stabilising solution"):
        # the cart position is unweighted and marginally stable: not detectable
        make_controller("lqr", make_system("cartpole"), state_cost=None, action_cost=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pendulum", "pendubot", "quadrotor2d"])
def test_mpc_beats_open_loop_under_noise(name):
    """Re-planning corrects what the noise does to a replayed plan (on the cart-pole, whose
    noise is small next to its swing-up, both score alike: benchmarks/RESULTS.md)."""
    system = make_system(name, sigma=1.0)
    mpc = evaluate_policy(make_controller("ilqr-mpc", system), system, num_episodes=10)
    open_loop = evaluate_policy(make_controller("ilqr", system), system, num_episodes=10)
    assert mpc.mean > open_loop.mean


# ---------------------------------------------------------------------- sampling-based MPC
def test_cem_returns_are_the_envs_undiscounted_returns_with_termination():
    from sdec_trl.baselines import CrossEntropyMPC

    cartpole = make_system("cartpole")  # leaving the track: -1000 once, then the episode ends
    env = make_env(cartpole, num_envs=4, seed=3)
    td = env.reset()
    actions = torch.linspace(-1, 1, 4)[:, None, None].expand(4, 190, 1).contiguous()
    start, total, alive = td["state"].clone(), torch.zeros(4), torch.ones(4, dtype=torch.bool)
    for t in range(190):
        td["action"] = actions[:, t]
        nxt = env.step(td)["next"]
        total += nxt["reward"][:, 0] * alive
        alive &= ~nxt["done"][:, 0]
        td = nxt
    assert not bool(alive[[0, 3]].any())  # full force either way reaches the track's end
    mpc = CrossEntropyMPC(cartpole)
    torch.testing.assert_close(mpc.returns(start, actions), total, rtol=1e-5, atol=1e-3)


def test_cem_mpc_stays_in_the_box_and_swings_the_pendulum_up():
    pendulum = make_system("pendulum")
    policy = make_controller(
        "cem-mpc", pendulum, horizon=30, samples=64, iterations=3, elites=8, seed=1
    )
    env = make_env(pendulum, num_envs=6, seed=0)
    with torch.no_grad():
        rollout = env.rollout(200, policy)
    assert bool((rollout["action"].abs() <= 2.0).all())
    final = rollout["next", "state"][:, -20:]
    upright = torch.remainder(final[..., 0] + math.pi, 2 * math.pi) - math.pi
    assert upright.abs().max() < 0.2  # every episode ends balanced near theta = 0
    zero = TensorDictModule(
        lambda s: torch.zeros(*s.shape[:-1], 1), in_keys=["state"], out_keys=["action"]
    )
    fresh = make_controller("cem-mpc", pendulum, horizon=30, samples=64, iterations=3, elites=8)
    assert evaluate_policy(fresh, pendulum, num_episodes=6).mean > (
        evaluate_policy(zero, pendulum, num_episodes=6).mean + 500
    )


def test_cem_mpc_bad_options():
    pendulum = make_system("pendulum")
    with pytest.raises(ValueError, match=r"elites \(9\) must not exceed samples \(8\)"):
        make_controller("cem-mpc", pendulum, samples=8, elites=9)
    with pytest.raises(ValueError, match=r"momentum must lie in \[0, 1\)"):
        make_controller("cem-mpc", pendulum, momentum=1.0)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        make_controller("cem-mpc", pendulum, horizon=0)
