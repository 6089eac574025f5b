"""What a training cost costs the drone: the LQR of each cost, scored on the drone's own reward.

The drone's random-feature and Nystrom recipes train on its reward minus ``c`` times the LQR's
extra weights (``quadrotor2d.regularising_cost``; ``c = 300``). A policy optimal for that
training problem is not optimal for the drone's reward; the LQR with the same weights (the
library's ``make_controller("lqr", ...)`` with ``state_cost`` / ``action_cost``) is near-optimal
for it about the hover, so its return on the drone's own reward is about the best a perfectly
learned policy of that training problem scores. Finding 19 of benchmarks/RESULTS.md. Prints,
for each weighting, the return on the starts of ``--eval-seed`` (7, ours) and on the protocol's.
``--costs C ...`` prints instead, for each training cost ``c``, the LQR of the costed training
system itself (``make_system("quadrotor2d", sigma, training_cost=c)``, the library's LQR weights
``lqr_weights``, the one the value prior is built from) scored on the drone's own reward
(findings 29 and 30).

    python benchmarks/drone_cost_bias.py   # about 20 s, one thread
    python benchmarks/drone_cost_bias.py --costs 0 10 30 60 100 300
"""

from __future__ import annotations

import argparse

import torch

from sdec_trl import make_system
from sdec_trl.baselines import make_controller
from sdec_trl.baselines.controllers import lqr_weights
from sdec_trl.baselines.lqr import make_lqr_policy
from sdec_trl.evaluation import evaluate_policy
from sdec_trl.systems.quadrotor2d import REGULARISING_ACTION_COST, REGULARISING_STATE_COST


def _weights() -> list[tuple[str, list[float], float]]:
    state, action = list(REGULARISING_STATE_COST), REGULARISING_ACTION_COST
    scaled = lambda c: [c * w for w in state]  # noqa: E731
    return [
        ("the library's LQR (c = 1)", state, action),
        ("the recipe's training cost (c = 300)", scaled(300), 300 * action),
        ("c = 100", scaled(100), 100 * action),
        ("action 0.3, states at c = 1", state, 0.3),
        ("action 0.3, states at c = 30", scaled(30), 0.3),
        ("action 0.3, states at c = 100", scaled(100), 0.3),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--eval-seed", type=int, default=7)
    parser.add_argument(
        "--costs", type=float, nargs="+", help="training costs c: the costed systems' LQR"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.costs:
        _costed(args.costs, args.eval_seed)
        return
    print(
        f"{'sigma':>5s}  {'LQR weights':38s} {'seed ' + str(args.eval_seed):>9s} {'protocol':>9s}"
    )
    for sigma in (0.0, 1.0):
        system = make_system("quadrotor2d", sigma)
        for label, state_cost, action_cost in _weights():
            policy = make_controller("lqr", system, state_cost=state_cost, action_cost=action_cost)
            ours = evaluate_policy(policy, system, seed=args.eval_seed).mean
            protocol = evaluate_policy(policy, system).mean
            print(f"{sigma:5.1f}  {label:38s} {ours:9.3f} {protocol:9.3f}")


def _costed(costs: list[float], eval_seed: int) -> None:
    """The LQR of each costed training system, on the drone's own reward."""
    print(f"{'sigma':>5s}  {'c':>6s} {'seed ' + str(eval_seed):>9s} {'protocol':>9s}")
    for sigma in (0.0, 1.0):
        system = make_system("quadrotor2d", sigma)
        for c in costs:
            costed = make_system("quadrotor2d", sigma, training_cost=c)
            policy = make_lqr_policy(costed, **lqr_weights(costed))
            ours = evaluate_policy(policy, system, seed=eval_seed).mean
            protocol = evaluate_policy(policy, system).mean
            print(f"{sigma:5.1f}  {c:6g} {ours:9.3f} {protocol:9.3f}")


if __name__ == "__main__":
    main()
