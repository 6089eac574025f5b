"""Is it the actor or the critic? A SAC run's actor against the greedy policy of its critic.

Loads a SAC run folder (its checkpoint), and evaluates on the protocol's starts (or those of
``--eval-seed``): the trained actor's deterministic action, and the critic-greedy policy
``argmax_a min_j Q_j(s, a)`` over a grid of actions (``--grid`` points per action coordinate).
If the two agree, the policy is as good as its critic allows and the critic is what limits
it. With ``--dp`` (pendulum only) it also runs the dynamic-programming optimum on the same
starts and says where the actor's gap to it lies, start by start.

    python benchmarks/critic_greedy.py RUN [RUN ...] [--eval-seed 7] [--grid 201] [--dp]
"""

from __future__ import annotations

import argparse

import torch
from tensordict.nn import TensorDictModule

from sdec_trl.baselines import make_controller
from sdec_trl.evaluation import EVAL_SEED, evaluate_policy
from sdec_trl.training.registry import get_algorithm, load_run_policy
from sdec_trl.training.run import RunDirectory


def critic_greedy_policy(critic, params, system, grid: int) -> TensorDictModule:
    """``argmax_a min_j Q_j(s, a)`` over ``grid`` points per action coordinate, as a policy
    on ``"state"`` (a spectral critic and its stacked head parameters)."""
    unit = torch.linspace(0.0, 1.0, grid)
    unit = (
        unit[:, None]
        if system.action_dim == 1
        else torch.cartesian_prod(*[unit] * system.action_dim)
    )
    actions = system.action_low + (system.action_high - system.action_low) * unit

    def greedy(state):
        n, k = state.shape[0], actions.shape[0]
        s = state[:, None].expand(n, k, -1).reshape(n * k, -1)
        a = actions.to(state)[None].expand(n, k, -1).reshape(n * k, -1)
        with torch.no_grad():
            q = critic.values(s, a, params).min(0)[0].reshape(n, k)
        return actions.to(state)[q.argmax(1)]

    return TensorDictModule(greedy, in_keys=["state"], out_keys=["action"])


def actor_and_critic_greedy(run_dir, grid: int):
    """The run's actor and its critic maximised over a grid of actions (the double-Q minimum),
    from one read of the checkpoint; with the run's system, config and frames."""
    _, system, config, frames = load_run_policy(run_dir)  # checks the run and its checkpoint
    if config.algo != "sac" or config.features == "mlp":
        raise ValueError(f"{run_dir}: a SDEC-SAC run (spectral critic) is needed.")
    algorithm = get_algorithm(config.algo)
    parts = algorithm.make_components(config, system)
    algorithm.load_policy(parts, RunDirectory(run_dir).load_checkpoint(None)["algo"])
    critic = parts["critic"].module
    params = parts["loss"].qvalue_network_params.get("module")
    policy = critic_greedy_policy(critic, params, system, grid)
    return parts["actor"], policy, system, config, frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--grid", type=int, default=201)
    parser.add_argument("--dp", action="store_true", help="pendulum: the DP optimum beside")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        actor, policy, system, config, frames = actor_and_critic_greedy(run, args.grid)
        by_actor = evaluate_policy(actor, system, seed=args.eval_seed)
        greedy = evaluate_policy(policy, system, seed=args.eval_seed)
        print(
            f"{run} ({config.system}, sigma {config.sigma:g}, {frames} frames, eval seed "
            f"{args.eval_seed}): actor {by_actor.mean:.3f}, critic-greedy {greedy.mean:.3f} "
            f"({args.grid} points per action coordinate)",
            flush=True,
        )
        if args.dp:
            dp = make_controller("dp", system)
            optimum = torch.tensor(evaluate_policy(dp, system, seed=args.eval_seed).returns)
            gap = optimum - torch.tensor(by_actor.returns)
            big = gap > 10.0
            q10, q50, q90 = gap.quantile(torch.tensor([0.1, 0.5, 0.9], dtype=gap.dtype)).tolist()
            print(
                f"  DP optimum {optimum.mean():.3f}; the actor's gap per start: mean "
                f"{gap.mean():.2f}, quantiles 10/50/90 % {q10:.2f} / {q50:.2f} / {q90:.2f}; "
                f"{int(big.sum())} starts with a gap > 10 hold {float(gap[big].sum() / gap.sum()):.0%} "
                "of it",
                flush=True,
            )


if __name__ == "__main__":
    main()
