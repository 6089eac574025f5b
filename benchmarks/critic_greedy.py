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

from sdec_trl import make_system
from sdec_trl.baselines import make_controller
from sdec_trl.evaluation import EVAL_SEED, evaluate_policy
from sdec_trl.training.config import load_config
from sdec_trl.training.registry import load_run_policy
from sdec_trl.training.run import RunDirectory
from sdec_trl.training.sac import make_sac_components


def critic_greedy_policy(run_dir, grid: int) -> TensorDictModule:
    """The run's critic, maximised over a grid of actions (the double-Q minimum)."""
    run = RunDirectory(run_dir)
    config = load_config(run.config_path)
    if config.algo != "sac" or config.features == "mlp":
        raise ValueError(f"{run_dir}: a SDEC-SAC run (spectral critic) is needed.")
    system = make_system(config.system, config.sigma)
    parts = make_sac_components(config, system)
    parts["loss"].load_state_dict(run.load_checkpoint(None)["algo"]["loss"])
    critic = parts["critic"].module
    params = parts["loss"].qvalue_network_params.get("module")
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--grid", type=int, default=201)
    parser.add_argument("--dp", action="store_true", help="pendulum: the DP optimum beside")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        actor, system, config, frames = load_run_policy(run)
        by_actor = evaluate_policy(actor, system, seed=args.eval_seed)
        greedy = evaluate_policy(critic_greedy_policy(run, args.grid), system, seed=args.eval_seed)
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
