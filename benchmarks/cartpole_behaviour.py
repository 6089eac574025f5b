"""What a cart-pole controller does: where its return goes by start, and whether it catches the pole.

For trained runs (``--runs DIR ...``, the deterministic policy of each run's checkpoint) and
controllers of the library (``--controllers NAME ...``), on the protocol's 50 starts or those of
``--eval-seed``: the return, the fraction of steps within 0.3 rad of upright, the mean
``|action|``, and the return of each start, the starts sorted by their initial angle (0 hangs
down, pi is upright). Used for finding 15 of benchmarks/RESULTS.md.

    python benchmarks/cartpole_behaviour.py --runs RUN --controllers ilqr --eval-seed 7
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
from sdec_trl.training.registry import load_run_policy


def rollout(policy, sigma: float, seed: int, episodes: int):
    """``(theta0, returns, fraction near upright, mean |a|)`` of ``episodes`` episodes."""
    system = make_system("cartpole", sigma)
    env = ControlEnv(system, num_envs=episodes, seed=seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        data = env.rollout(system.horizon, policy, break_when_any_done=False)
    done = data["next", "done"][..., 0]
    # an episode ends at its first done (leaving the track); count its steps up to there
    alive = torch.ones_like(done)
    alive[:, 1:] = ~done[:, :-1]
    alive = alive.cumprod(1).double()
    returns = (data["next", "reward"][..., 0].double() * alive).sum(1)
    theta = data["next", "state"][..., 2]
    near = ((theta % (2 * math.pi) - math.pi).abs() < 0.3).double()
    upright = float((near * alive).sum() / alive.sum())
    mean_abs_action = float((data["action"][..., 0].abs().double() * alive).sum() / alive.sum())
    return data["state"][:, 0, 2], returns, upright, mean_abs_action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="*", default=[])
    parser.add_argument("--controllers", nargs="*", default=[])
    parser.add_argument("--sigma", type=float, default=0.0)
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--every", type=int, default=3, help="print every k-th start")
    args = parser.parse_args()
    torch.set_num_threads(1)
    system = make_system("cartpole", args.sigma)
    labels, results = [], []
    for run in args.runs:
        policy, run_system = load_run_policy(run)[:2]
        if run_system.name != "cartpole":
            raise ValueError(f"{run} was trained on {run_system.name!r}, not the cart-pole.")
        labels.append(run.rstrip("/").split("/")[-1])
        results.append(rollout(policy, args.sigma, args.eval_seed, args.episodes))
    for name in args.controllers:
        labels.append(name)
        results.append(rollout(make_controller(name, system), args.sigma, args.eval_seed, args.episodes))  # fmt: skip
    if not results:
        parser.error("give --runs and/or --controllers")
    print(
        f"# cart-pole, sigma {args.sigma:g}, eval seed {args.eval_seed}, {args.episodes} episodes"
    )
    for label, (_, returns, upright, action) in zip(labels, results):
        print(f"{label}: return {float(returns.mean()):.1f}; steps within 0.3 rad of upright "
              f"{100 * upright:.1f} %; mean |a| {action:.3f}")  # fmt: skip
    theta0 = results[0][0]
    print("theta0 " + " ".join(f"{label[-14:]:>14s}" for label in labels))
    for i in theta0.argsort().tolist()[:: args.every]:
        print(f"{float(theta0[i]):6.2f} " + " ".join(f"{float(r[1][i]):14.1f}" for r in results))


if __name__ == "__main__":
    main()
