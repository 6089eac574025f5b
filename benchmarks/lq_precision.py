"""Precision near a goal (issue #11 item 4): SDEC-SAC against LQR where LQR is optimal.

``--task lq``: a noisy double integrator with a quadratic reward, ``p' = p + dt v``,
``v' = v + dt u`` (noise on ``v``), ``r = -(p^2 + 0.1 v^2 + 0.5 u^2)``, ``u`` in [-1, 1],
starts ``p ~ U(-0.4, 0.4)``, ``v ~ U(-0.2, 0.2)``: the LQR law (gain about [1.3, 1.6]) stays
inside the box from every start (the script checks it), so the LQR about the origin is the
optimal policy. ``--task balance``: the nonlinear stabilisation task of
:func:`pendulum_balance` (the library's pendulum started near the top), against LQR, the
receding-horizon iLQR (``ilqr-mpc``, warm-started from the LQR closed loop) and dynamic
programming on a grid.

Prints the evaluation return (the protocol: 50 fixed starts, deterministic policy) of the
model-based controllers and of SDEC-SAC per seed, the ratio to LQR, and the learned policy's
action at the goal (a steady-state offset shows there). With ``--validation-seed`` each run's
deployed policy is its checkpoint of best return on those starts (the library's
``validation_seed``), reported on the protocol's.

    python benchmarks/lq_precision.py [--task lq] [--steps 20000] [--seeds 0 1 2] [--features rff] [--validation-seed 8] [--set k=v ...] [--references lqr] [--run-dir DIR [--resume]]
"""

import argparse
import functools
import tempfile
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sdec_trl import ControlSystem, make_env
from sdec_trl.baselines import make_controller
from sdec_trl.evaluation import EVAL_SEED, evaluate_policy
from sdec_trl.modules.actor import tanh_normal_parts
from sdec_trl.systems import pendulum
from sdec_trl.training import SACTrainer
from sdec_trl.training.config import parse_assignments
from sdec_trl.training.recipes import make_config

DT = 0.1


def _f(s, a):
    p, v = s.unbind(-1)
    v = v + DT * a[..., 0]
    return torch.stack([p + DT * v, v], -1)


def _r(s, a, action_cost=0.5):
    return -(s[..., 0] ** 2 + 0.1 * s[..., 1] ** 2 + action_cost * a[..., 0] ** 2)


def _s0(batch_size, generator):
    u = torch.rand(batch_size, 2, generator=generator, device=generator.device)
    return (2.0 * u - 1.0) * torch.tensor([0.4, 0.2], device=generator.device)


def double_integrator(sigma: float = 1.0, action_cost: float = 0.5) -> ControlSystem:
    """The LQ task; ``action_cost`` (the weight of ``u^2``) other than 0.5 is a diagnostic
    variant (``benchmarks/fit_precision.py``), named ``double_integrator_u<cost>``."""
    name = "double_integrator" if action_cost == 0.5 else f"double_integrator_u{action_cost:g}"
    return ControlSystem(
        name=name, state_dim=2, action_dim=1, dynamics=_f,
        reward=functools.partial(_r, action_cost=action_cost),
        sample_initial_state=_s0, action_low=[-1.0], action_high=[1.0],
        noise_std=[0.0, sigma * DT], horizon=100, dt=DT, gamma=0.99,
        observation_low=[-2.0, -2.0], observation_high=[2.0, 2.0],
        target_state=[0.0, 0.0], target_action=[0.0], reward_max=0.0,
    )  # fmt: skip


def _balance_s0(batch_size, generator):
    u = torch.rand(batch_size, 2, generator=generator, device=generator.device)
    return (2.0 * u - 1.0) * torch.tensor([0.3, 0.5], device=generator.device)


def _balance_r(s, a, extra_cost=0.0):
    return pendulum.reward(s, a) - extra_cost * a[..., 0] ** 2


def pendulum_balance(sigma: float = 1.0, action_cost: float = 0.001) -> ControlSystem:
    """The nonlinear stabilisation task: the library's pendulum (dynamics, reward, noise, torque
    bound 2) started near the top, ``theta ~ U(-0.3, 0.3)``, ``theta_dot ~ U(-0.5, 0.5)``, 100
    steps (5 s). Gravity's torque ``15 sin(theta)`` against at most ``3 * 2``: the bound binds
    from ``|theta| > 0.41`` at rest, so the law must be right where the system is not linear.
    ``action_cost`` other than the pendulum's 0.001 is a diagnostic variant
    (``benchmarks/fit_precision.py``), named ``pendulum_balance_u<cost>``."""
    name = "pendulum_balance" if action_cost == 0.001 else f"pendulum_balance_u{action_cost:g}"
    reward = pendulum.reward
    if action_cost != 0.001:
        reward = functools.partial(_balance_r, extra_cost=action_cost - 0.001)
    return ControlSystem(
        name=name, state_dim=2, action_dim=1, dynamics=pendulum.dynamics,
        reward=reward, observe=pendulum.observe, sample_initial_state=_balance_s0,
        action_low=[-pendulum.MAX_TORQUE], action_high=[pendulum.MAX_TORQUE],
        noise_std=[0.0, sigma * pendulum.DT], horizon=100, dt=pendulum.DT, gamma=0.99,
        observation_low=[-1.0, -1.0, -pendulum.MAX_SPEED],
        observation_high=[1.0, 1.0, pendulum.MAX_SPEED], target_state=[0.0, 0.0],
        target_action=[0.0], reward_max=0.0, angle_coordinates=[0],
        reflection=pendulum.REFLECTION,
    )  # fmt: skip


def action_at_goal(actor, system) -> float:
    """The deterministic action (the mode, ``tanh(loc)`` in the box) of a tanh-Gaussian actor
    at the origin, the goal state (first coordinate)."""
    net, low, high = tanh_normal_parts(actor)
    with torch.no_grad():
        loc, _ = net(system.observe(torch.zeros(1, system.state_dim)))
        at_goal = (high + low) / 2 + (high - low) / 2 * torch.tanh(loc)
    return float(at_goal.flatten()[0])


def settled_state(policy, make_task, seed: int = EVAL_SEED) -> list[float]:
    """Where the closed loop comes to rest: the mean state after the horizon, noise-free
    (``make_task(0)``), deterministic policy, from the 50 evaluation starts (a steady-state
    offset shows here; LQR's is the goal, 0)."""
    system = make_task(0.0)
    env = make_env(system, num_envs=50, seed=seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        last = env.rollout(system.horizon, policy)["next", "state"][:, -1]
    return [round(float(v), 4) for v in last.mean(0)]


#: the model-based references of each task (controller, options)
REFERENCES = {
    "lq": [("lqr", {})],
    "balance": [
        ("lqr", {}),
        ("ilqr-mpc", {"horizon": 40, "replan_every": 1, "iterations": 3,
                      "initial_iterations": 100, "initial_guess": ("target", "lqr")}),
        ("dp", {"state_low": (None, -8.0), "state_high": (None, 8.0)}),
    ],
}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=sorted(REFERENCES), default="lq")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=None, help="default: steps / 4")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--features", default="rff")
    parser.add_argument("--sigma", type=float, default=None, help="default: 0.5 (lq), 1 (balance)")
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--validation-seed", type=int, default=None)
    parser.add_argument("--set", nargs="*", default=[], help="config overrides k=v")
    parser.add_argument(
        "--references", nargs="+", default=None,
        help="the model-based references to evaluate (default: all of the task's; lqr always, "
        "it sets the ratios)",
    )  # fmt: skip
    parser.add_argument(
        "--run-dir", default=None,
        help="keep each seed's run in RUN_DIR/seed<S> (checkpoints, CSV logs) instead of a "
        "temporary folder",
    )  # fmt: skip
    parser.add_argument("--resume", action="store_true", help="continue the runs kept in --run-dir")
    args = parser.parse_args()
    if args.resume and args.run_dir is None:
        parser.error("--resume needs --run-dir (the folder of the runs to continue)")
    torch.set_num_threads(1)
    known = [name for name, _ in REFERENCES[args.task]]
    unknown = sorted(set(args.references or ()) - set(known))
    if unknown:
        parser.error(f"--references {unknown} are not references of --task {args.task}: {known}")
    wanted = set(args.references or known) | {"lqr"}  # LQR sets the ratios
    make_task = double_integrator if args.task == "lq" else pendulum_balance
    system = make_task((0.5 if args.task == "lq" else 1.0) if args.sigma is None else args.sigma)
    lqr = None
    for name, options in REFERENCES[args.task]:
        if name not in wanted:
            continue
        t0 = time.time()
        policy = make_controller(name, system, **options)
        result = evaluate_policy(policy, system, seed=args.eval_seed)
        line = f"{name}: {result.mean:.4f} +- {result.std:.4f} ({time.time() - t0:.0f} s)"
        if name != "dp":  # (the grid policy is indexed by the episode step of its own env)
            line += f"; settles at {settled_state(policy, make_task, args.eval_seed)}"
        if name == "lqr":
            lqr = result
            with torch.no_grad():
                env = make_env(system, num_envs=50, seed=args.eval_seed)
                peak = env.rollout(system.horizon, policy)["action"].abs().max()
            bound = float(system.action_high.max())
            line += f" (largest |u| on the evaluation starts: {float(peak):.3f}, the box {bound:g})"
        print(line, flush=True)
    extra = parse_assignments(args.set)
    for seed in args.seeds:
        config = make_config(
            "sac", system=system.name, features=args.features, seed=seed,
            total_steps=args.steps, eval_every=args.eval_every or args.steps // 4, threads=1,
            eval_seed=args.eval_seed, validation_seed=args.validation_seed, **extra,
        )  # fmt: skip
        t0 = time.time()
        with tempfile.TemporaryDirectory() as tmp:
            run_dir = tmp if args.run_dir is None else f"{args.run_dir}/seed{seed}"
            trainer = SACTrainer(config, run_dir, system=system, progress=False, resume=args.resume)
            summary = trainer.train()
            at_goal = action_at_goal(trainer.actor, system)
            settled = settled_state(trainer.actor, make_task, args.eval_seed)
        curve = ", ".join(f"{e['mean']:.3f}" for e in summary["evaluations"])
        final = summary["final_return_mean"]
        line = (
            f"SDEC-SAC {args.features} seed {seed}: last {final:.4f} (LQR ratio "
            f"{final / lqr.mean:.3f}); curve {curve}; action at the goal {at_goal:+.4f} "
            f"(LQR: 0); settles at {settled}; {time.time() - t0:.0f} s"
        )
        if summary["best"] is not None:
            best = summary["best"]
            line += (
                f"; chosen on validation starts: {best['mean']:.4f} at {best['frames']} "
                f"(LQR ratio {best['mean'] / lqr.mean:.3f})"
            )
        print(line, flush=True)


if __name__ == "__main__":
    main()
