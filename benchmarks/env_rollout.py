"""Throughput of the batched ControlEnv: N envs x T steps, per system.

Prints the wall-clock time of a batched rollout (a fixed random action sequence, drawn beforehand
so that only the env is timed), through TorchRL's ``step_and_maybe_reset`` (what the Collector
calls) and, for reference, the bare system dynamics alone (the floor set by the physics).

    python benchmarks/env_rollout.py [--num-envs 4096] [--steps 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch

from sdec_trl import make_env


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
        f"{'system':12s} {'env (s)':>9s} {'dynamics only (s)':>18s} {'env steps/s':>14s} {'overhead':>9s}"
    )
    for name in args.systems:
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

        run_env()  # warm-up
        t_env = best_of(run_env, args.repeats)
        t_dyn = best_of(run_dynamics, args.repeats)
        print(
            f"{name:12s} {t_env:9.3f} {t_dyn:18.3f} {n * steps / t_env:14.3g} {t_env / t_dyn:8.1f}x"
        )


if __name__ == "__main__":
    main()
