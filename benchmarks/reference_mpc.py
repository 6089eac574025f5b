"""Near-optimal model-based references of issue #11: a controller of the library with a large budget.

Runs a controller of :func:`sdec_trl.baselines.make_controller` (by default ``cem-mpc``:
cross-entropy MPC on the true model, horizon = the whole remaining episode, 1024 sequences x 6
iterations per control step) on the evaluation protocol (50 fixed starts, or the starts of
``--eval-seed``) and prints the return, for the systems and noise levels given. One thread;
about 13 min (sigma 0) and 18 min (sigma 1) for the cart-pole's ``cem-mpc`` on a 2-core box
with the other core busy. ``--lq`` also prints the optimal cost of the system's
linear-quadratic approximation about its target over the episode (finite-horizon Riccati
recursion, no action bounds) from the same starts: what a controller that holds the target
would pay, to read a reference against.

    python benchmarks/reference_mpc.py [--systems cartpole] [--sigmas 0 1] [--samples 1024]
    python benchmarks/reference_mpc.py --systems pendubot --sigmas 0 --controller ilqr-mpc \
        --set horizon=60 replan_every=1 --eval-seed 7 --lq
"""

import argparse
import time

import torch

from sdec_trl import make_system
from sdec_trl.baselines import make_controller
from sdec_trl.baselines.lqr import linear_quadratic_model, lqr_gain
from sdec_trl.envs import ControlEnv
from sdec_trl.evaluation import EVAL_SEED, evaluate_policy
from sdec_trl.training.config import parse_assignments


def finite_horizon_lq_cost(system, starts: torch.Tensor) -> torch.Tensor:
    """``e0^T P_0 e0`` of the LQ approximation over the system's horizon (``P_T = 0``)."""
    model = linear_quadratic_model(system)
    A, B, Q, R, N = model.A, model.B, model.Q, model.R, model.N
    P = torch.zeros_like(Q)
    for _ in range(system.horizon):
        K = lqr_gain(A, B, R, P, N)  # the gain of this stage against the cost-to-go after it
        P = Q + A.T @ P @ A - (A.T @ P @ B + N) @ K
    error = system.state_error(starts.to(P), model.target_state)
    return torch.einsum("bi,ij,bj->b", error, P, error)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=["cartpole"])
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 1.0])
    parser.add_argument("--controller", default="cem-mpc")
    parser.add_argument("--horizon", type=int, default=200, help="cem-mpc only")
    parser.add_argument("--samples", type=int, default=1024, help="cem-mpc only")
    parser.add_argument("--iterations", type=int, default=6, help="cem-mpc only")
    parser.add_argument("--elites", type=int, default=64, help="cem-mpc only")
    parser.add_argument("--set", nargs="*", default=[], help="controller options k=v")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--lq", action="store_true", help="also the finite-horizon LQ cost")
    args = parser.parse_args()
    torch.set_num_threads(1)
    options = {}
    if args.controller == "cem-mpc":
        options = dict(
            horizon=args.horizon, samples=args.samples, iterations=args.iterations,
            elites=args.elites, noise_correlation=0.95, init_std=1.0,
        )  # fmt: skip
    options.update(parse_assignments(args.set))
    for name in args.systems:
        for sigma in args.sigmas:
            system = make_system(name, sigma)
            if args.lq:
                env = ControlEnv(system, num_envs=args.episodes, seed=args.eval_seed)
                cost = finite_horizon_lq_cost(system, env.reset()["state"].double())
                print(
                    f"{name} sigma={sigma:g} LQ approximation, {system.horizon} steps, no "
                    f"bounds: return {-cost.mean():.3f} (starts from {-cost.max():.3f} to "
                    f"{-cost.min():.3f})",
                    flush=True,
                )
            t0 = time.time()
            policy = make_controller(args.controller, system, **options)
            result = evaluate_policy(
                policy, system, num_episodes=args.episodes, seed=args.eval_seed
            )
            print(
                f"{name} sigma={sigma:g} {args.controller} {options} (eval seed "
                f"{args.eval_seed}): {result.mean:.3f} +- {result.std:.3f} "
                f"({time.time() - t0:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
