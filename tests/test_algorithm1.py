"""Algorithm 1: LSPE recovers a known Q, the exact solve is the loss minimiser, the log-linear
policy and the NPG step, and a short run on the pendulum."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sdec_trl import make_env, make_system
from sdec_trl.cli import main
from sdec_trl.envs import DiscountedResets
from sdec_trl.evaluation import evaluate_policy
from sdec_trl.losses import LSPELoss, NaturalPolicyGradient
from sdec_trl.modules import (
    GridCategorical,
    LogLinearPolicy,
    action_grid,
    loglinear,
    make_loglinear_actor,
)
from sdec_trl.training import NPGConfig, NPGTrainer, read_scalar
from sdec_trl.training.trainer import TrainingDivergedError
from sdec_trl.transforms import RandomFourierFeatures


def finite_mdp(num_states=5, num_actions=3, gamma=0.9, seed=0):
    """A random finite MDP, a stochastic policy, and its exact Q^pi."""
    g = torch.Generator().manual_seed(seed)
    sa = num_states * num_actions
    transition = torch.rand(sa, num_states, generator=g, dtype=torch.float64) ** 3
    transition /= transition.sum(-1, keepdim=True)  # P(s' | s, a), rows indexed by (s, a)
    reward = torch.randn(sa, generator=g, dtype=torch.float64)
    policy = torch.rand(num_states, num_actions, generator=g, dtype=torch.float64)
    policy /= policy.sum(-1, keepdim=True)
    # P_pi[(s, a), (s', a')] = P(s' | s, a) pi(a' | s')
    p_pi = (transition[:, :, None] * policy[None]).reshape(sa, sa)
    q = torch.linalg.solve(torch.eye(sa, dtype=torch.float64) - gamma * p_pi, reward)
    return transition, reward, policy, p_pi, q


def expected_samples(p_pi, reward):
    """One row per (s, a): one-hot phi(s, a) and the expected next features E[phi(s', a')]."""
    sa = len(reward)
    return TensorDict(
        {
            "features": torch.eye(sa, dtype=torch.float64),
            ("next", "features"): p_pi,
            ("next", "reward"): reward[:, None],
            ("next", "terminated"): torch.zeros(sa, 1, dtype=torch.bool),
        },
        batch_size=[sa],
    )


def test_lspe_recovers_q_pi_of_a_finite_mdp_exactly():
    *_, p_pi, q = finite_mdp()
    td = expected_samples(p_pi, finite_mdp()[1])
    lspe = LSPELoss(len(q), gamma=0.9, ridge=0.0, num_iterations=400)
    solution = lspe.solve(td)
    torch.testing.assert_close(solution.weight, q, rtol=0, atol=1e-12)
    assert solution.bellman_residual.item() < 1e-12
    assert solution.condition_number.item() == pytest.approx(1.0)  # one-hot: G = I / n
    torch.testing.assert_close(lspe.weight.detach(), q)


def test_the_gamma_to_the_T_term_is_visible_for_small_T():
    _, reward, _, p_pi, q = finite_mdp(gamma=0.9)
    td = expected_samples(p_pi, reward)
    lspe = LSPELoss(len(q), gamma=0.9, ridge=0.0)
    errors = {
        t: (lspe.solve(td, num_iterations=t, write=False).weight - q).abs().max().item()
        for t in (5, 10, 20, 40)
    }
    bound = q.abs().max().item()
    for t, err in errors.items():
        # w_T = sum_{t<T} gamma^t P_pi^t r, so the error is gamma^T P_pi^T Q: at most gamma^T |Q|
        assert err <= 0.9**t * bound * (1 + 1e-9)
        assert err >= 0.9**t * bound * 0.01  # and it does not vanish faster than gamma^T
    assert 0.9**-10 / 2 < errors[10] / errors[20] < 0.9**-10 * 2


def test_lspe_from_sampled_transitions_converges_as_samples_grow():
    transition, reward, policy, _, q = finite_mdp(gamma=0.8, seed=1)
    sa = transition.shape[0]

    def sampled(n, seed):
        g = torch.Generator().manual_seed(seed)
        idx = torch.randint(sa, (n,), generator=g)
        s_next = torch.multinomial(transition[idx], 1, generator=g)[:, 0]
        a_next = torch.multinomial(policy[s_next], 1, generator=g)[:, 0]
        next_idx = s_next * policy.shape[1] + a_next
        eye = torch.eye(sa, dtype=torch.float64)
        return TensorDict(
            {
                "features": eye[idx],
                ("next", "features"): eye[next_idx],
                ("next", "reward"): reward[idx, None],
            },
            batch_size=[n],
        )

    lspe = LSPELoss(sa, gamma=0.8, ridge=0.0, num_iterations=300)
    err = {
        n: sum(
            (lspe.solve(sampled(n, s), write=False).weight - q).square().mean().sqrt().item()
            for s in range(4)
        )
        / 4
        for n in (1000, 16000)
    }
    assert err[16000] < 0.1
    assert 2.5 < err[1000] / err[16000] < 6.5  # Monte-Carlo rate n^-1/2: sqrt(16) = 4


def test_exact_solve_equals_the_gradient_descent_minimiser_of_the_loss():
    g = torch.Generator().manual_seed(0)
    n, m = 400, 6
    td = TensorDict(
        {
            "features": torch.randn(n, m, generator=g, dtype=torch.float64),
            ("next", "features"): torch.randn(n, m, generator=g, dtype=torch.float64),
            ("next", "reward"): torch.randn(n, 1, generator=g, dtype=torch.float64),
            ("next", "terminated"): torch.rand(n, 1, generator=g) < 0.1,
        },
        batch_size=[n],
    )
    lspe = LSPELoss(m, gamma=0.95, ridge=1e-2)
    w_t = torch.randn(m, generator=g, dtype=torch.float64)
    exact = lspe.solve(td, num_iterations=1, initial=w_t, write=False).weight
    lspe.target_weight.copy_(w_t)
    opt = torch.optim.LBFGS(
        [lspe.weight], lr=1.0, max_iter=200, tolerance_grad=1e-14, tolerance_change=1e-16
    )

    def closure():
        opt.zero_grad()
        loss = lspe(td)["loss_lspe"]
        loss.backward()
        return loss

    for _ in range(5):
        opt.step(closure)
    torch.testing.assert_close(lspe.weight.detach(), exact, rtol=0, atol=1e-8)
    # and the loss at the exact solution is no larger than anywhere nearby
    with torch.no_grad():
        lspe.weight.copy_(exact)
        best = lspe(td)["loss_lspe"].item()
        lspe.weight.add_(1e-3)
        assert lspe(td)["loss_lspe"].item() > best


def test_heads_are_solved_independently_in_one_batch():
    _, r1, _, p1, q1 = finite_mdp(seed=2)
    _, r2, _, p2, q2 = finite_mdp(seed=3)
    td = torch.stack([expected_samples(p1, r1), expected_samples(p2, r2)])
    lspe = LSPELoss(len(q1), gamma=0.9, ridge=0.0, num_iterations=400, num_heads=(2,))
    torch.testing.assert_close(lspe.solve(td).weight, torch.stack([q1, q2]), rtol=0, atol=1e-10)


def test_degenerate_features_are_reported():
    phi = torch.randn(100, 3, dtype=torch.float64)
    phi = torch.cat([phi, phi[:, :1]], -1)  # a duplicated feature: rank 3 of 4
    td = TensorDict(
        {"features": phi, ("next", "features"): 0.5 * phi, ("next", "reward"): torch.randn(100, 1)},
        [100],
    )
    with pytest.raises(ValueError, match=r"not positive definite .*degenerate.*Assumption 3"):
        LSPELoss(4, ridge=0.0).solve(td)
    with pytest.warns(UserWarning, match="ill-conditioned"):
        solution = LSPELoss(4, ridge=1e-8).solve(td)
    assert solution.condition_number.item() > 1e12
    assert solution.min_eigenvalue.item() < 1e-12
    quiet = LSPELoss(4, ridge=1e-8, warn_ill_conditioned=False).solve(td)
    assert quiet.as_dict()["lspe/condition_number"] > 1e12


def test_lspe_bad_input():
    with pytest.raises(ValueError, match="gamma must lie in"):
        LSPELoss(3, gamma=1.0)
    with pytest.raises(ValueError, match="ridge must be a finite number >= 0"):
        LSPELoss(3, ridge=-1.0)
    with pytest.raises(ValueError, match="num_iterations must be an integer >= 1"):
        LSPELoss(3, num_iterations=0)
    td = TensorDict(
        {
            "features": torch.zeros(5, 2),
            ("next", "features"): torch.zeros(5, 2),
            ("next", "reward"): torch.zeros(5, 1),
        },
        [5],
    )
    with pytest.raises(ValueError, match="features and next features of width 3"):
        LSPELoss(3).solve(td)


# ---------------------------------------------------------------------------- the policy
SYSTEM = make_system("pendulum", sigma=1.0)


def test_log_linear_logits_in_blocks_equal_the_whole_batch(monkeypatch):
    # a 2-D action grid (the drone: 21 x 21 candidates) is evaluated in bounded blocks
    drone = make_system("quadrotor2d")
    feats = RandomFourierFeatures(drone, 16, seed=0)
    policy = LogLinearPolicy(feats, action_grid(drone, 5))
    policy.theta.copy_(torch.randn(17, dtype=torch.float64))
    s = drone.sample_initial_state(12, torch.Generator().manual_seed(0)).reshape(3, 4, -1)
    whole = policy(s)
    monkeypatch.setattr(loglinear, "CHUNK_ELEMENTS", 25 * 17 * 5)  # blocks of 5 states
    blocks = policy(s)
    assert blocks.shape == (3, 4, 25)
    torch.testing.assert_close(blocks, whole, rtol=0, atol=0)
    assert policy(s[:0]).shape == (0, 4, 25)


def test_log_linear_probabilities_are_the_normalised_exponentials():
    feats = RandomFourierFeatures(SYSTEM, 24, seed=0)
    grid = action_grid(SYSTEM, 9)
    policy = LogLinearPolicy(feats, grid)
    policy.theta.copy_(torch.randn(25, dtype=torch.float64))
    s = SYSTEM.sample_initial_state(7, torch.Generator().manual_seed(0))
    probs = policy.probabilities(s)
    torch.testing.assert_close(probs.sum(-1), torch.ones(7))
    by_hand = torch.stack(
        [feats.phi(s, grid[k].expand(7, 1)).double() @ policy.theta for k in range(9)], -1
    )
    torch.testing.assert_close(probs.double(), torch.softmax(by_hand, -1), rtol=1e-5, atol=1e-6)
    actor = make_loglinear_actor(feats, grid)
    actor.module[0].module.theta.copy_(policy.theta)
    td = TensorDict({"state": s}, [7])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = actor(td.clone())["action"]
    torch.testing.assert_close(greedy, grid[by_hand.argmax(-1)])
    with set_exploration_type(ExplorationType.RANDOM):
        one = actor(td.clone())["action"]
    assert torch.isin(one, grid).all()
    torch.manual_seed(0)
    draws = actor.get_dist(td.clone()).sample((4000,))
    # every draw is a candidate, and the frequencies follow pi(a | s) for the first state
    assert torch.isin(draws, grid).all()
    freq = torch.stack([(draws[:, 0, 0] == grid[k, 0]).float().mean() for k in range(9)])
    assert (freq - probs[0]).abs().max() < 0.03


def test_grid_categorical_log_prob_and_grid():
    grid = action_grid(make_system("quadrotor2d"), (3, 4))
    assert grid.shape == (12, 2)
    assert grid.min() == -1 and grid.max() == 1
    dist = GridCategorical(torch.log(torch.arange(1.0, 13.0))[None], grid)
    torch.testing.assert_close(dist.log_prob(grid[5][None]), torch.log(torch.tensor([6.0 / 78.0])))
    torch.testing.assert_close(dist.mode, grid[11][None])
    with pytest.raises(ValueError, match="resolution must be an integer >= 2 or 2 such integers"):
        action_grid(make_system("quadrotor2d"), (3,))
    with pytest.raises(ValueError, match="candidates must lie in the system's action box"):
        LogLinearPolicy(RandomFourierFeatures(SYSTEM, 4, seed=0), torch.tensor([[0.0], [3.0]]))


def test_npg_step_is_eta_times_w():
    feats = RandomFourierFeatures(SYSTEM, 16, seed=0)
    policy = LogLinearPolicy(feats, action_grid(SYSTEM, 5))
    policy.theta.copy_(torch.randn(17, dtype=torch.float64))
    before = policy.theta.clone()
    env = make_env(SYSTEM, num_envs=50, seed=0)
    data = env.rollout(20).reshape(-1)
    data["features"] = feats.phi(data["state"], data["action"])
    data["next", "features"] = feats.phi(data["next", "state"], data["action"])
    npg = NaturalPolicyGradient(
        policy, LSPELoss(17, ridge=1e-3, warn_ill_conditioned=False), step_size=0.25
    )
    out, solution = npg.step(data)
    torch.testing.assert_close(policy.theta - before, 0.25 * solution.weight, rtol=0, atol=1e-12)
    torch.testing.assert_close(out["theta_step"], 0.25 * solution.weight)
    with pytest.raises(ValueError, match="step_size must be a finite number > 0"):
        NaturalPolicyGradient(policy, LSPELoss(17), step_size=0.0)
    with pytest.raises(ValueError, match="feature width 17"):
        NaturalPolicyGradient(policy, LSPELoss(16), step_size=1.0)


def test_discounted_resets_truncate_with_probability_one_minus_gamma():
    env = TransformedEnv(
        make_env("pendulum", num_envs=2000, seed=0), DiscountedResets(0.95, seed=1)
    )
    roll = env.rollout(5, break_when_any_done=False)
    rate = roll["next", "truncated"].float().mean().item()
    assert abs(rate - 0.05) < 0.01
    assert not roll["next", "terminated"].any()
    assert (roll["next", "done"] == roll["next", "truncated"]).all()


# ---------------------------------------------------------------------------- training
def npg_config(**over):
    kw = dict(
        system="pendulum",
        sigma=0.0,
        num_envs=50,
        samples_per_iteration=5000,
        total_steps=10000,
        eval_every=5000,
        eval_episodes=20,
        num_features=256,
        action_resolution=11,
        threads=1,
    )
    kw.update(over)
    return NPGConfig(**kw)


def test_algorithm_1_improves_clearly_over_the_uniform_policy(tmp_path):
    # one iteration of 10000 samples of the uniform policy pi_0 with 512 random features
    config = npg_config(
        num_features=512, samples_per_iteration=10000, total_steps=10000, eval_every=10000
    )
    trainer = NPGTrainer(config, tmp_path / "run", progress=False)
    uniform = evaluate_policy(_sampling(trainer.actor), trainer.eval_system, num_episodes=20)
    summary = trainer.train()
    assert uniform.mean < -1000
    assert summary["final_return_mean"] > uniform.mean + 600
    assert read_scalar(tmp_path / "run", "lspe/condition_number")


def _sampling(actor):
    """Uniformly random candidates: the initial policy pi_0 (theta = 0) of Algorithm 1."""
    from tensordict.nn import TensorDictModule

    candidates = actor.module[0].module.candidates
    return TensorDictModule(
        lambda s: candidates[torch.randint(len(candidates), s.shape[:-1])],
        in_keys=["state"],
        out_keys=["action"],
    )


def test_npg_resume_is_exact(tmp_path):
    small = dict(samples_per_iteration=1000, num_features=32, eval_every=1000, occupancy=True)
    full = NPGTrainer(npg_config(total_steps=3000, **small), tmp_path / "full", progress=False)
    full.train()
    NPGTrainer(npg_config(total_steps=1000, **small), tmp_path / "half", progress=False).train()
    resumed = NPGTrainer(
        npg_config(total_steps=3000, **small), tmp_path / "half", resume=True, progress=False
    )
    resumed.train()
    torch.testing.assert_close(full.npg.policy.theta, resumed.npg.policy.theta, rtol=0, atol=0)
    assert [e["mean"] for e in full.evaluations] == [e["mean"] for e in resumed.evaluations]


def test_cli_trains_and_evaluates_algorithm_1(tmp_path, capsys):
    run = tmp_path / "npg"
    assert (
        main(
            [
                "train",
                "--algo",
                "npg",
                "--system",
                "pendulum",
                "--features",
                "rff",
                "--num-features",
                "32",
                "--num-envs",
                "20",
                "--samples-per-iteration",
                "400",
                "--steps",
                "800",
                "--eval-every",
                "800",
                "--eval-episodes",
                "4",
                "--action-resolution",
                "5",
                "--out",
                str(run),
                "--no-progress",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    assert "trained npg on pendulum" in capsys.readouterr().out
    assert main(["eval", str(run), "--episodes", "5"]) == 0
    assert "npg:rff on pendulum" in capsys.readouterr().out
    assert main(["train", "--algo", "npg", "--batch-size", "64", "--out", str(tmp_path / "x")]) == 2
    assert "do not apply to --algo npg" in capsys.readouterr().err
    assert math.isfinite(read_scalar(run, "eval/return_mean")[-1][1])


def test_a_diverged_lspe_stops_training_with_a_clear_error(tmp_path, monkeypatch):
    small = dict(samples_per_iteration=1000, num_features=32, total_steps=3000, eval_every=3000)
    trainer = NPGTrainer(npg_config(**small), tmp_path / "run", progress=False)
    solve = trainer.lspe.solve

    def exploding(*args, **kwargs):  # what a diverged fixed-point iteration returns
        solution = solve(*args, **kwargs)
        solution.weight.mul_(1e300)
        return solution

    monkeypatch.setattr(trainer.lspe, "solve", exploding)
    with pytest.raises(TrainingDivergedError, match=r"Algorithm 1 diverged at iteration 1.*logits"):
        trainer.train()
