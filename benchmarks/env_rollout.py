"""Throughput of the batched ControlEnv: N envs x T steps, per system.

Prints the wall-clock time of a batched rollout (a fixed random action sequence, drawn beforehand
so that only the env is timed), through TorchRL's ``step_and_maybe_reset`` (what the Collector
calls) and, for reference, the bare system dynamics alone (the floor set by the physics). The
pendubot is also timed with its derivative as it was before issue 15 (item 5: the textbook
expressions, 45 operations per evaluation, against the closed form of now), in the same run.

    python benchmarks/env_rollout.py [--num-envs 4096] [--steps 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch

from sdec_trl import make_env
from sdec_trl.systems import pendubot


def pendubot_derivative_before(x, tau):
    """The pendubot's derivative before issue 15 (the same values, more operations)."""
    p = pendubot
    th1, th2, dth1, dth2 = x.unbind(-1)
    c2, s2 = torch.cos(th2), torch.sin(th2)
    m11 = p.D1 + p.D2 + 2.0 * p.D3 * c2
    m12 = p.D2 + p.D3 * c2
    m22 = p.D2
    h1 = -p.D3 * s2 * dth2 * dth1 - p.D3 * s2 * (dth1 + dth2) * dth2
    h2 = p.D3 * s2 * dth1 * dth1
    g1 = p.D4 * p.GRAVITY * torch.cos(th1) + p.D5 * p.GRAVITY * torch.cos(th1 + th2)
    g2 = p.D5 * p.GRAVITY * torch.cos(th1 + th2)
    rhs1, rhs2 = tau - h1 - g1, -h2 - g2
    det = m11 * m22 - m12 * m12
    ddth1 = (m22 * rhs1 - m12 * rhs2) / det
    ddth2 = (-m12 * rhs1 + m11 * rhs2) / det
    return torch.stack([dth1, dth2, ddth1, ddth2], -1)


def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--systems", nargs="+", default=["pendulum", "pendubot", "cartpole", "quadrotor2d"]
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n, steps = args.num_envs, args.steps
    print(
        f"# {n} envs x {steps} steps, sigma = 1, {args.threads} thread(s), torch {torch.__version__}"
    )
    print(
        f"{'system':18s} {'env (s)':>9s} {'dynamics only (s)':>18s} {'env steps/s':>14s} {'overhead':>9s}"
    )
    variants = [(name, None) for name in args.systems]
    if "pendubot" in args.systems:
        variants.insert(variants.index(("pendubot", None)), ("pendubot", "before"))
    for name, variant in variants:
        env = make_env(name, num_envs=n, sigma=1.0, seed=0)
        gen = torch.Generator().manual_seed(0)
        low, high = env.system.action_low.float(), env.system.action_high.float()
        actions = low + (high - low) * torch.rand(steps, n, env.system.action_dim, generator=gen)

        def run_env(env=env, actions=actions):
            td = env.reset()
            for t in range(steps):
                td["action"] = actions[t]
                _, td = env.step_and_maybe_reset(td)

        def run_dynamics(env=env, actions=actions, gen=gen):
            s = env.system.sample_initial_state(n, gen)
            for t in range(steps):
                env.system.reward(s, actions[t])
                s = env.system.dynamics(s, actions[t])

        now = pendubot._derivative
        if variant == "before":
            pendubot._derivative = pendubot_derivative_before
        try:
            run_env()  # warm-up
            t_env = best_of(run_env, args.repeats)
            t_dyn = best_of(run_dynamics, args.repeats)
        finally:
            pendubot._derivative = now
        label = name if variant is None else f"{name} ({variant})"
        print(
            f"{label:18s} {t_env:9.3f} {t_dyn:18.3f} {n * steps / t_env:14.3g} {t_env / t_dyn:8.1f}x"
        )


if __name__ == "__main__":
    main()
