"""Precision near a goal (issue #11 item 4): SDEC-SAC against LQR where LQR is optimal.

A noisy double integrator with a quadratic reward, ``p' = p + dt v``, ``v' = v + dt u`` (noise
on ``v``), ``r = -(p^2 + 0.1 v^2 + 0.5 u^2)``, ``u`` in [-1, 1], starts ``p ~ U(-0.4, 0.4)``,
``v ~ U(-0.2, 0.2)``: the LQR law (gain about [1.3, 1.6]) stays inside the box from every start
(the script checks it), so the LQR about the origin is the optimal policy. Prints
the evaluation return (the protocol: 50 fixed starts, deterministic policy) of LQR and of
SDEC-SAC per seed, the ratio, and the learned policy's action at the goal (a steady-state
offset shows there).

    python benchmarks/lq_precision.py [--steps 20000] [--seeds 0 1 2] [--features rff] [--set k=v ...]
"""

import argparse
import tempfile
import time

import torch

from sdec_trl import ControlSystem, make_env
from sdec_trl.baselines import make_controller
from sdec_trl.evaluation import EVAL_SEED, evaluate_policy
from sdec_trl.modules.actor import tanh_normal_parts
from sdec_trl.training import SACTrainer
from sdec_trl.training.recipes import make_config

DT = 0.1


def _f(s, a):
    p, v = s.unbind(-1)
    v = v + DT * a[..., 0]
    return torch.stack([p + DT * v, v], -1)


def _r(s, a):
    return -(s[..., 0] ** 2 + 0.1 * s[..., 1] ** 2 + 0.5 * a[..., 0] ** 2)


def _s0(batch_size, generator):
    u = torch.rand(batch_size, 2, generator=generator, device=generator.device)
    return (2.0 * u - 1.0) * torch.tensor([0.4, 0.2], device=generator.device)


def double_integrator(sigma: float = 1.0) -> ControlSystem:
    return ControlSystem(
        name="double_integrator", state_dim=2, action_dim=1, dynamics=_f, reward=_r,
        sample_initial_state=_s0, action_low=[-1.0], action_high=[1.0],
        noise_std=[0.0, sigma * DT], horizon=100, dt=DT, gamma=0.99,
        observation_low=[-2.0, -2.0], observation_high=[2.0, 2.0],
        target_state=[0.0, 0.0], target_action=[0.0], reward_max=0.0,
    )  # fmt: skip


def action_at_goal(actor, system) -> float:
    """The deterministic action (the mode, ``tanh(loc)`` in the box) of a tanh-Gaussian actor
    at the origin, the goal state (first coordinate)."""
    net, low, high = tanh_normal_parts(actor)
    with torch.no_grad():
        loc, _ = net(system.observe(torch.zeros(1, system.state_dim)))
        at_goal = (high + low) / 2 + (high - low) / 2 * torch.tanh(loc)
    return float(at_goal.flatten()[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--features", default="rff")
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--set", nargs="*", default=[], help="config overrides k=v")
    args = parser.parse_args()
    torch.set_num_threads(1)
    system = double_integrator(args.sigma)
    lqr_policy = make_controller("lqr", system)
    lqr = evaluate_policy(lqr_policy, system)
    with torch.no_grad():
        peak = make_env(system, num_envs=50, seed=EVAL_SEED).rollout(100, lqr_policy)["action"]
    print(
        f"LQR: {lqr.mean:.4f} +- {lqr.std:.4f} (largest |u| on the evaluation starts: "
        f"{float(peak.abs().max()):.3f}, the box is 1)"
    )
    extra = {k: eval(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    for seed in args.seeds:
        config = make_config(
            "sac", system=system.name, features=args.features, seed=seed,
            total_steps=args.steps, eval_every=args.steps // 4, threads=1, **extra,
        )  # fmt: skip
        t0 = time.time()
        with tempfile.TemporaryDirectory() as tmp:
            trainer = SACTrainer(config, tmp, system=system, progress=False)
            summary = trainer.train()
            at_goal = action_at_goal(trainer.actor, system)
        curve = ", ".join(f"{e['mean']:.3f}" for e in summary["evaluations"])
        ratio = summary["final_return_mean"] / lqr.mean
        print(
            f"SDEC-SAC {args.features} seed {seed}: {summary['final_return_mean']:.4f} "
            f"(LQR ratio {ratio:.3f}); curve {curve}; action at the goal "
            f"{at_goal:+.4f} (LQR: 0); {time.time() - t0:.0f} s"
        )


if __name__ == "__main__":
    main()
