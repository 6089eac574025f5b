"""Collection cost per frame: the SAC actor as TorchRL's ProbabilisticActor against TanhNormalPolicy.

Issue 15, item 4. A TorchRL ``Collector`` over N pendulum envs (sigma = 1), set up as the SAC
trainer sets it up (``device`` given, so no per-step device casts), with (a) the actor of
``make_actor`` (``ProbabilisticActor`` + ``TanhNormal``, what the trainer collected with
before) and (b) :class:`~sdec_trl.modules.TanhNormalPolicy` over the same network (what it
collects with now; the same draws and actions, tested). Each round is ``--steps`` env steps of
every env; the two policies alternate ``--repeats`` times in one process and the median is
printed, in milliseconds per frame (one frame = one env step of one env), for each env count.

    python benchmarks/collection_policy.py [--threads 1] [--envs 8 64 256] [--steps 25]
"""

import argparse
import statistics
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from sdec_trl import make_env
from sdec_trl.modules import TanhNormalPolicy, make_actor


def time_policy(env, policy, steps: int, rounds: int) -> float:
    """Milliseconds per frame over ``rounds`` collection rounds (after one warm-up round)."""
    collector = Collector(
        env,
        policy,
        frames_per_batch=steps * env.num_envs,
        total_frames=-1,
        exploration_type=ExplorationType.RANDOM,
        device="cpu",
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)
    next(batches)
    t0 = time.perf_counter()
    for _ in range(rounds):
        next(batches)
    elapsed = time.perf_counter() - t0
    collector.shutdown()
    return elapsed / (rounds * steps * env.num_envs) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--envs", type=int, nargs="+", default=[8, 64, 256])
    parser.add_argument("--steps", type=int, default=25, help="env steps per env and round")
    parser.add_argument("--frames", type=int, default=20000, help="timed frames per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# pendulum, sigma 1, {args.steps} steps per env and round, {args.threads} thread(s), "
          f"torch {torch.__version__}; median of {args.repeats} alternating measurements")  # fmt: skip
    print(
        f"{'envs':>5} {'ProbabilisticActor':>19} {'TanhNormalPolicy':>17} {'ratio':>6}  (ms/frame)"
    )
    for num_envs in args.envs:
        env = make_env("pendulum", num_envs=num_envs, sigma=1.0, seed=0)
        actor = make_actor(env.system)
        policies = {"actor": actor, "lean": TanhNormalPolicy(actor)}
        rounds = max(2, args.frames // (args.steps * num_envs))
        times = {name: [] for name in policies}
        with torch.no_grad():
            for _ in range(args.repeats):
                for name, policy in policies.items():
                    times[name].append(time_policy(env, policy, args.steps, rounds))
        a, b = (statistics.median(times[k]) for k in ("actor", "lean"))
        print(f"{num_envs:>5} {a:>19.4f} {b:>17.4f} {a / b:>6.2f}")


if __name__ == "__main__":
    main()
