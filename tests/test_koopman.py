"""The DKUC baseline: the lifted model, its loss, the quadratic cost fit and the linear MPC."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from sdec_trl import make_system
from sdec_trl.baselines import LinearMPC, QuadraticCost, fit_quadratic_cost, solve_dare
from sdec_trl.baselines.koopman_mpc import angle_pairs
from sdec_trl.losses import KoopmanLoss
from sdec_trl.modules import KoopmanModel

A_TRUE = torch.tensor([[0.9, 0.2, 0.0], [-0.1, 0.8, 0.1], [0.0, 0.05, 0.95]], dtype=torch.float64)
B_TRUE = torch.tensor([[0.0], [0.1], [0.3]], dtype=torch.float64)
C_TRUE = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64)


def _linear_data(n=2000, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    u = torch.randn(n, 1, generator=g, dtype=torch.float64)
    return x, u, x @ A_TRUE.T + u @ B_TRUE.T + C_TRUE


def _linear_model(lift_dim=0, **kwargs):
    return KoopmanModel(3, 1, lift_dim=lift_dim, **kwargs).double()


def test_least_squares_recovers_a_linear_system_exactly():
    x, u, x_next = _linear_data()
    model = _linear_model()
    residual = model.fit_linear_(x, u, x_next, ridge=0.0)
    assert residual < 1e-10
    torch.testing.assert_close(model.A.detach(), A_TRUE, atol=1e-9, rtol=0)
    torch.testing.assert_close(model.B.detach(), B_TRUE, atol=1e-9, rtol=0)
    torch.testing.assert_close(model.c.detach(), C_TRUE, atol=1e-9, rtol=0)


def test_with_learned_observables_the_state_rows_stay_the_true_system():
    # z = [x, g(x)]: x' = A x + B u + c is representable, so the x-rows of the least-squares
    # fit are the true system and put no weight on the nonlinear observables
    x, u, x_next = _linear_data(4000)
    torch.manual_seed(0)
    model = _linear_model(lift_dim=6, hidden=(16,), activation="tanh")
    model.fit_linear_(x, u, x_next, ridge=0.0)
    torch.testing.assert_close(model.A.detach()[:3, :3], A_TRUE, atol=1e-7, rtol=0)
    torch.testing.assert_close(
        model.A.detach()[:3, 3:], torch.zeros(3, 6, dtype=torch.float64), atol=1e-7, rtol=0
    )
    torch.testing.assert_close(model.B.detach()[:3], B_TRUE, atol=1e-7, rtol=0)


def _windows(H=8, n=64, seed=1):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(n, 3, generator=g, dtype=torch.float64)
    u = torch.randn(n, H, 1, generator=g, dtype=torch.float64)
    obs, nxt, x = [], [], x0
    for k in range(H):
        obs.append(x)
        x = x @ A_TRUE.T + u[:, k] @ B_TRUE.T + C_TRUE
        nxt.append(x)
    return TensorDict(
        {
            "observation": torch.stack(obs, 1),
            "action": u,
            ("next", "observation"): torch.stack(nxt, 1),
        },
        [n, H],
    )


def test_gradient_training_on_the_multi_step_loss_identifies_the_system():
    torch.manual_seed(0)
    model = _linear_model()
    loss = KoopmanLoss(model)
    data = _windows()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(1500):
        out = loss(data)
        total = out["loss_state"] + out["loss_lifted"]
        first = float(total.detach()) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert float(out["prediction_rmse"]) < 1e-3 < first
    torch.testing.assert_close(model.A.detach(), A_TRUE, atol=2e-3, rtol=0)
    torch.testing.assert_close(model.B.detach(), B_TRUE, atol=2e-3, rtol=0)
    torch.testing.assert_close(model.c.detach(), C_TRUE, atol=2e-3, rtol=0)


def test_the_true_model_predicts_exactly_and_a_wrong_one_drifts():
    data = _windows(H=12)
    model = _linear_model()
    with torch.no_grad():
        model.A.copy_(A_TRUE), model.B.copy_(B_TRUE), model.c.copy_(C_TRUE)
    obs, act = data["observation"], data["action"]
    nxt = data["next", "observation"]
    err = model.prediction_error(obs, act, nxt, 5)
    assert err.shape == (5,) and float(err.max()) < 1e-12
    out = KoopmanLoss(model)(data).detach()
    assert float(out["loss_state"]) < 1e-20 and float(out["final_rmse"]) < 1e-10
    with torch.no_grad():
        model.B.mul_(1.5)
    err = model.prediction_error(obs, act, nxt, 5)
    assert bool((err[1:] > err[:-1]).all()) and float(err[0]) > 1e-3  # errors compound
    # a window that contains an invalid step is left out
    valid = torch.ones(obs.shape[:2], dtype=torch.bool)
    valid[:, 3] = False
    with pytest.raises(ValueError, match="no window"):
        model.prediction_error(obs, act, nxt, 12, valid=valid)


def test_the_loss_needs_windows_and_a_model():
    with pytest.raises(ValueError, match=r"\[B, H\]"):
        KoopmanLoss(_linear_model())(_windows().reshape(-1))
    with pytest.raises(ValueError, match="KoopmanModel"):
        KoopmanLoss(torch.nn.Linear(3, 3))
    with pytest.raises(ValueError, match="lifted_weight"):
        KoopmanLoss(_linear_model(), lifted_weight=-1.0)
    with pytest.raises(ValueError, match="width 3"):
        _linear_model().lift(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="lift_dim"):
        KoopmanModel(3, 1, lift_dim=-1)


def test_set_keys_renames_the_loss_inputs():
    loss = KoopmanLoss(_linear_model())
    loss.set_keys(observation="obs", next_observation=("next", "obs"))
    data = _windows()
    data.rename_key_("observation", "obs")
    data.rename_key_(("next", "observation"), ("next", "obs"))
    assert loss.in_keys == ["obs", "action", ("next", "obs")]
    assert torch.isfinite(loss(data)["loss_state"])


# ---------------------------------------------------------------------------- the cost
def test_the_cost_fit_recovers_the_pendubot_reward_exactly():
    # r = -[(sin th1 - 1)^2 + cos^2 th1 + th1_dot^2 + 0.01 (sin^2 th2 + (cos th2 - 1)^2
    #       + th2_dot^2 + a^2)]: quadratic in the observation about the upright
    system = make_system("pendubot")
    g = torch.Generator().manual_seed(0)
    s = system.sample_initial_state(2000, g) + torch.randn(2000, 4, generator=g)
    a = torch.rand(2000, 1, generator=g) * 2 - 1
    cost, rmse = fit_quadratic_cost(system, s, a)
    assert rmse < 1e-6  # the reward is evaluated in float32
    expected = torch.tensor([1.0, 1.0, 0.01, 0.01, 1.0, 0.01], dtype=torch.float64)
    torch.testing.assert_close(cost.obs_weight, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(cost.action_weight, torch.tensor([0.01], dtype=torch.float64))
    reward = system.reward(s, a).double()
    torch.testing.assert_close(cost(system.observe(s), a).double(), -reward, atol=1e-5, rtol=0)


def test_the_cost_fit_adds_weights_and_floors_the_action_weight():
    system = make_system("quadrotor2d")  # r = -[px^2 + (pz - 0.5)^2]: no action term
    g = torch.Generator().manual_seed(0)
    s = system.sample_initial_state(500, g) + torch.randn(500, 6, generator=g)
    a = torch.rand(500, 2, generator=g) * 2 - 1
    extra = [0.1, 0, 0, 0, 0, 0, 0.2]
    cost, _ = fit_quadratic_cost(system, s, a, obs_weight=extra, min_action_weight=1e-3)
    expected = torch.tensor([1.1, 0, 1, 0, 0, 0, 0.2], dtype=torch.float64)
    torch.testing.assert_close(cost.obs_weight, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(cost.action_weight, torch.full((2,), 1e-3, dtype=torch.float64))
    with pytest.raises(ValueError, match="obs_weight"):
        fit_quadratic_cost(system, s, a, obs_weight=-1.0)
    with pytest.raises(ValueError, match="action_weight > 0"):
        QuadraticCost(torch.ones(2), torch.zeros(1), torch.zeros(2), torch.zeros(1))


def test_an_angle_s_cos_and_sin_share_one_weight():
    # the pendulum's theta^2 is fitted by q |(cos, sin) - (1, 0)|^2 = 2 q (1 - cos theta): one
    # weight for the pair, so the cost is increasing all the way round, about q theta^2 at the
    # goal (with free weights the fit would load cos alone, flat at the goal)
    system = make_system("pendulum")
    g = torch.Generator().manual_seed(0)
    s = system.sample_initial_state(3000, g)
    a = torch.rand(3000, 1, generator=g) * 4 - 2
    cost, _ = fit_quadratic_cost(system, s, a)
    q = cost.obs_weight
    assert float(q[0]) == float(q[1]) > 0.5
    assert angle_pairs(system.observe(s)) == [(0, 1)]
    assert angle_pairs(make_system("pendubot").observe(torch.randn(100, 4))) == [(0, 1), (2, 3)]
    assert angle_pairs(torch.randn(100, 3)) == []


# ---------------------------------------------------------------------------- the MPC
def _double_integrator():
    model = KoopmanModel(2, 1, lift_dim=0).double()
    A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float64)
    B = torch.tensor([[0.005], [0.1]], dtype=torch.float64)
    with torch.no_grad():
        model.A.copy_(A), model.B.copy_(B)
    q, r = torch.tensor([1.0, 0.1], dtype=torch.float64), torch.tensor([0.05], dtype=torch.float64)
    cost = QuadraticCost(q, r, torch.zeros(2), torch.zeros(1))
    return model, cost, A, B, q, r


def test_the_mpc_is_the_lqr_where_the_box_is_not_active():
    model, cost, A, B, q, r = _double_integrator()
    mpc = LinearMPC(model, cost, torch.tensor([-10.0]), torch.tensor([10.0]), horizon=300)
    P = solve_dare(A, B, torch.diag(q), torch.diag(r))
    K = torch.linalg.solve(torch.diag(r) + B.T @ P @ B, B.T @ P @ A)
    x = torch.tensor([[0.3, -0.2], [-0.5, 0.4], [0.1, 0.1]], dtype=torch.float64)
    torch.testing.assert_close(mpc(x), -x @ K.T, atol=1e-7, rtol=0)


def test_the_mpc_respects_the_box_and_beats_the_clipped_lqr():
    model, cost, A, B, q, r = _double_integrator()
    low, high = torch.tensor([-1.0]), torch.tensor([0.5])
    H = 40
    mpc = LinearMPC(model, cost, low, high, horizon=H)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(64, 2, generator=g, dtype=torch.float64) * 5
    plan = mpc.plan(x0)
    assert plan.shape == (64, H, 1)
    assert bool((plan >= -1.0 - 1e-12).all() and (plan <= 0.5 + 1e-12).all())
    assert bool(((plan == -1.0) | (plan == 0.5)).any())  # the box is active

    def rollout_cost(x, actions):
        total = torch.zeros(x.shape[0], dtype=torch.float64)
        for k in range(H):
            u = actions(x, k)
            x = x @ A.T + u @ B.T
            total += (q * x.square()).sum(-1) + (r * u.square()).sum(-1)
        return total

    P = solve_dare(A, B, torch.diag(q), torch.diag(r))
    K = torch.linalg.solve(torch.diag(r) + B.T @ P @ B, B.T @ P @ A)
    clipped = rollout_cost(x0, lambda x, k: (-x @ K.T).clamp(-1.0, 0.5))
    planned = rollout_cost(x0, lambda x, k: plan[:, k])
    assert bool((planned <= clipped + 1e-9).all())
    assert float((clipped - planned).max()) > 1e-3  # strictly better somewhere


def test_the_mpc_refuses_mismatched_parts():
    model, cost, *_ = _double_integrator()
    with pytest.raises(ValueError, match="action_low < action_high"):
        LinearMPC(model, cost, torch.tensor([1.0]), torch.tensor([-1.0]))
    with pytest.raises(ValueError, match="horizon"):
        LinearMPC(model, cost, torch.tensor([-1.0]), torch.tensor([1.0]), horizon=0)
    wrong = QuadraticCost(torch.ones(3), torch.ones(1), torch.zeros(3), torch.zeros(1))
    with pytest.raises(ValueError, match="width 3"):
        LinearMPC(model, wrong, torch.tensor([-1.0]), torch.tensor([1.0]))


def test_window_weights_reweight_the_loss():
    torch.manual_seed(0)
    model = _linear_model(lift_dim=2, hidden=(8,))
    loss = KoopmanLoss(model)
    data = _windows(H=4, n=6)
    plain = loss(data).detach()
    data.set("loss_weight", torch.full((6, 4, 1), 3.0, dtype=torch.float64))
    uniform = loss(data).detach()  # normalised to mean 1: the same loss
    torch.testing.assert_close(uniform["loss_state"], plain["loss_state"])
    w = torch.zeros(6, 4, 1, dtype=torch.float64)
    w[2] = 1.0
    data.set("loss_weight", w)
    only = loss(data).detach()
    alone = loss(data[2:3].exclude("loss_weight")).detach()
    torch.testing.assert_close(only["loss_state"], alone["loss_state"])
    torch.testing.assert_close(only["loss_lifted"], alone["loss_lifted"])
