"""What a drone controller does: does it hover, tilt away or spin, and what its critic prefers.

For trained runs (``--runs DIR ...``, the deterministic policy of each run's checkpoint) and
controllers of the library (``--controllers NAME ...``), on the protocol's 50 starts or those of
``--eval-seed``: the return; the mean over episodes of the position error, ``|theta|``,
``|theta_dot|`` and the two rotors' commands at a few steps; the fraction of steps spinning
(``|theta_dot| > 5`` rad/s) and the first step past 45 degrees of tilt. With ``--q``, for each
trained run with a critic, the critic's ``Q`` (the minimum over its heads, in the training
reward's units) at the starts along the two levers of the action: common thrust ``(u, u)`` and
differential thrust ``(0.8 - d, 0.8 + d)`` about the hover thrust. Used for findings 16 and 17
of benchmarks/RESULTS.md.

    python benchmarks/drone_behaviour.py --runs RUN --controllers lqr --eval-seed 7 --sigma 1 --q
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
from sdec_trl.training.registry import get_algorithm, load_run_policy
from sdec_trl.training.run import RunDirectory

STEPS = (5, 20, 50, 100, 179)
LEVER = torch.linspace(-1.0, 1.0, 9)


def behaviour(policy, sigma: float, seed: int, episodes: int) -> dict:
    system = make_system("quadrotor2d", sigma)
    env = ControlEnv(system, num_envs=episodes, seed=seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        data = env.rollout(system.horizon, policy, break_when_any_done=False)
    state, action = data["next", "state"].double(), data["action"].double()
    tilted = state[..., 4].abs() > math.radians(45.0)
    first = torch.where(tilted.any(1), tilted.double().argmax(1).double(), math.nan)
    return {
        "return": float(data["next", "reward"][..., 0].double().sum(1).mean()),
        "spinning": float((state[..., 5].abs() > 5.0).double().mean()),
        "tilted episodes": int(tilted.any(1).sum()),
        "first tilt (median step)": float(first.nanmedian()) if tilted.any() else math.nan,
        "rows": [
            (
                t,
                float(torch.hypot(state[:, t, 0], state[:, t, 2] - 0.5).mean()),
                float(state[:, t, 4].abs().mean()),
                float(state[:, t, 5].abs().mean()),
                action[:, t].mean(0).tolist(),
            )
            for t in STEPS
        ],
    }


def critic_levers(run: str, seed: int) -> tuple[list[float], list[float]] | None:
    """The run critic's ``Q`` at 20 starts along common and differential thrust."""
    _, system, config, _ = load_run_policy(run)
    algorithm = get_algorithm(config.algo)
    parts = algorithm.make_components(config, system)
    algorithm.load_policy(parts, RunDirectory(run).load_checkpoint(None)["algo"])
    if "critic" not in parts:
        return None
    critic = parts["critic"].module
    params = parts["loss"].qvalue_network_params.get("module")
    s0 = system.sample_initial_state(20, torch.Generator().manual_seed(seed))
    x = s0 if config.features in ("rff", "nystrom") else system.observe(s0)  # MLP: [o, a]
    hover = float(system.target_action[0])
    rows = []
    for actions in (
        [torch.full((20, 2), float(u)) for u in LEVER],
        [torch.tensor([[hover - d, hover + d]]).expand(20, 2).clamp(-1, 1) for d in LEVER],
    ):
        with torch.no_grad():
            rows.append([float(critic.values(x, a, params).min(0)[0].mean()) for a in actions])
    return rows[0], rows[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="*", default=[])
    parser.add_argument("--controllers", nargs="*", default=[])
    parser.add_argument("--sigma", type=float, default=0.0)
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--q", action="store_true", help="also probe each run's critic")
    args = parser.parse_args()
    torch.set_num_threads(1)
    system = make_system("quadrotor2d", args.sigma)
    subjects = []
    for run in args.runs:
        policy, run_system = load_run_policy(run)[:2]
        if run_system.name != "quadrotor2d":
            parser.error(f"{run} trained on {run_system.name!r}, not the drone.")
        subjects.append((run, policy))
    subjects += [(name, make_controller(name, system)) for name in args.controllers]
    for label, policy in subjects:
        out = behaviour(policy, args.sigma, args.eval_seed, args.episodes)
        print(
            f"{label}: return {out['return']:.2f}, spinning {100 * out['spinning']:.1f} % of the "
            f"steps, {out['tilted episodes']} of {args.episodes} episodes past 45 degrees "
            f"(median first step {out['first tilt (median step)']:.0f})"
        )
        print("  step  |position error|  |theta|  |theta_dot|  action (rotor 1, rotor 2)")
        for t, err, th, thd, a in out["rows"]:
            print(f"  {t:4d}  {err:16.3f}  {th:7.2f}  {thd:11.2f}  ({a[0]:+.2f}, {a[1]:+.2f})")
        if args.q and label in args.runs:
            levers = critic_levers(label, args.eval_seed + 4)
            if levers is None:
                print("  (no critic in this run)")
                continue
            for name, row in zip(("common (u, u)", "differential (0.8-d, 0.8+d)"), levers):
                cells = ", ".join(f"{u:+.2f}: {q:.2f}" for u, q in zip(LEVER.tolist(), row))
                print(f"  Q at the starts along {name}: {cells}")


if __name__ == "__main__":
    main()
