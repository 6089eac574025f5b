"""The ``sdec-trl`` command line.

Sub-commands:

- ``sdec-trl systems``: the built-in systems and their settings;
- ``sdec-trl rollout --system NAME``: a batched rollout of a random (or zero) policy, printing
  the mean and standard deviation of the episode return and the simulation speed.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import torch

from sdec_trl.systems import SYSTEMS, make_system

__all__ = ["build_parser", "main"]


def _cmd_systems(args: argparse.Namespace) -> int:
    print(
        f"{'name':12s} {'state':>5s} {'action':>6s} {'obs':>4s} {'horizon':>7s} {'dt':>6s}  description"
    )
    for name in SYSTEMS:
        s = make_system(name, sigma=args.sigma)
        print(
            f"{name:12s} {s.state_dim:5d} {s.action_dim:6d} {s.obs_dim:4d} {s.horizon:7d} "
            f"{s.dt:6.3f}  {s.description}"
        )
    return 0


def _cmd_rollout(args: argparse.Namespace) -> int:
    from sdec_trl.envs import make_env

    env = make_env(args.system, num_envs=args.num_envs, sigma=args.sigma, seed=args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    low, high = env.system.action_low.float(), env.system.action_high.float()
    td = env.reset()
    total = torch.zeros(args.num_envs)
    alive = torch.ones(args.num_envs, dtype=torch.bool)
    t0 = time.perf_counter()
    steps = 0
    while alive.any():
        if args.policy == "zero":
            td["action"] = torch.zeros(args.num_envs, env.system.action_dim).clamp(low, high)
        else:
            td["action"] = low + (high - low) * torch.rand(
                args.num_envs, env.system.action_dim, generator=gen
            )
        td = env.step(td)
        nxt = td["next"]
        total += nxt["reward"][:, 0] * alive
        alive &= ~nxt["done"][:, 0]
        td = nxt.clone()
        steps += 1
    elapsed = time.perf_counter() - t0
    print(
        f"{args.system} sigma={args.sigma} policy={args.policy}: return "
        f"{total.mean():.3f} +- {total.std():.3f} over {args.num_envs} episodes "
        f"({args.num_envs * steps / elapsed:.3g} env steps/s)"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``sdec-trl``."""
    parser = argparse.ArgumentParser(
        prog="sdec-trl",
        description="Spectral Dynamics Embedding Control (SDEC) with TorchRL.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("systems", help="list the built-in systems")
    p.add_argument("--sigma", type=float, default=0.0)
    p.set_defaults(func=_cmd_systems)

    p = sub.add_parser("rollout", help="batched rollout of a random or zero policy")
    p.add_argument("--system", default="pendulum", choices=sorted(SYSTEMS))
    p.add_argument("--sigma", type=float, default=0.0)
    p.add_argument("--num-envs", type=int, default=50)
    p.add_argument("--policy", choices=["random", "zero"], default="random")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_rollout)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sdec-trl`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:
        print(f"sdec-trl {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
