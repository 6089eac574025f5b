"""What a pendubot controller does over an episode: where its cost goes and what link 2 does.

For trained runs (``--runs DIR ...``, the deterministic policy of each run's checkpoint) and
controllers of the library (``--controller NAME --set k=v``), on the protocol's 50 starts or
those of ``--eval-seed``: the return, the mean cumulative reward at steps 25, 50, 100, 150 and
200, the cost per step over the last 20 steps, how many episodes swing link 2 over
(``|theta2| > 2.6`` at some step) and the final state (link 1's error from upright,
``|theta1_dot|``, ``|theta2_dot|``). Used for finding 11 of benchmarks/RESULTS.md.

    python benchmarks/pendubot_behaviour.py --controller ilqr --sigma 0
    python benchmarks/pendubot_behaviour.py --runs runs/bench_quick2/runs/pendubot_sigma0_sdec-rff_seed0_3f00e5c9
"""

from __future__ import annotations

import argparse
import math

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sdec_trl import make_system
from sdec_trl.baselines import make_controller
from sdec_trl.envs import ControlEnv
from sdec_trl.evaluation import EVAL_SEED
from sdec_trl.training.config import parse_assignments
from sdec_trl.training.registry import load_run_policy


def describe(label: str, policy, sigma: float, seed: int) -> None:
    system = make_system("pendubot", sigma)
    env = ControlEnv(system, num_envs=50, seed=seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(system.horizon, policy, break_when_any_done=False)
    reward = rollout["next", "reward"][..., 0].double()
    state = rollout["next", "state"].double()
    cum = reward.cumsum(1).mean(0)
    final = state[:, -1]
    print(f"{label} (sigma {sigma:g}, eval seed {seed}): return {reward.sum(1).mean():.3f}")
    print("  mean cumulative reward at steps 25, 50, 100, 150, 200: "
          + ", ".join(f"{float(cum[k - 1]):.3f}" for k in (25, 50, 100, 150, 200)))  # fmt: skip
    print(
        f"  cost per step over the last 20 steps {float(-reward[:, -20:].mean()):.4f}; "
        f"episodes swinging link 2 over: {int((state[..., 1].abs().amax(1) > 2.6).sum())}/50; "
        f"final |theta1 - pi/2| {float((final[:, 0] - math.pi / 2).abs().mean()):.3f}, "
        f"|theta1_dot| {float(final[:, 2].abs().mean()):.3f}, "
        f"|theta2_dot| {float(final[:, 3].abs().mean()):.3f}",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="*", default=[], help="trained run folders")
    parser.add_argument("--controller", help="a controller of sdec_trl.baselines")
    parser.add_argument("--set", nargs="*", default=[], help="controller options k=v")
    parser.add_argument("--sigma", type=float, default=None, help="default: the run's")
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        policy, _, config, frames = load_run_policy(run)
        sigma = config.sigma if args.sigma is None else args.sigma
        describe(f"{run} ({frames} frames)", policy, sigma, args.eval_seed)
    if args.controller:
        sigma = 0.0 if args.sigma is None else args.sigma
        options = parse_assignments(args.set)
        policy = make_controller(args.controller, make_system("pendubot", sigma), **options)
        describe(f"{args.controller} {options}", policy, sigma, args.eval_seed)


if __name__ == "__main__":
    main()
