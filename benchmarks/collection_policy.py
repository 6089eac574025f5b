"""Collection cost per frame: the SAC actor as TorchRL's ProbabilisticActor against TanhNormalPolicy.

Issue 15, item 4. A TorchRL ``Collector`` over N pendulum envs (sigma = 1), set up as the SAC
trainer sets it up (``device`` given, so no per-step device casts), with (a) the actor of
``make_actor`` (``ProbabilisticActor`` + ``TanhNormal``, what the trainer collected with
before) and (b) :class:`~sdec_trl.modules.TanhNormalPolicy` over the same network (what it
collects with now; the same draws and actions, tested). Each round is ``--steps`` env steps of
every env; the two policies alternate ``--repeats`` times in one process and the median is
printed, in milliseconds per frame (one frame = one env step of one env), for each env count.
With ``--loop``, also the whole SAC training loop (issue 15, item 1's setting: pendulum, 512
random features, batch 256, 8 envs, one update per frame, evaluations excluded) collecting
with each policy, alternating, in updates per second after the first (compiling) round.

    python benchmarks/collection_policy.py [--threads 1] [--envs 8 64 256] [--steps 25] [--loop]
"""

import argparse
import statistics
import tempfile
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from sdec_trl import make_env
from sdec_trl.modules import TanhNormalPolicy, make_actor
from sdec_trl.training import SACConfig, SACTrainer
from sdec_trl.training import sac as sac_module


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


def loop_rate(lean: bool, frames: int, threads: int) -> float:
    """Updates per second of the SAC loop after its first round of updates."""
    config = SACConfig(
        system="pendulum", sigma=1.0, num_features=512, batch_size=256, total_steps=frames,
        warmup_steps=1000, eval_every=10 * frames, eval_episodes=1, threads=threads,
    )  # fmt: skip
    # the trainer collects through sac_module.TanhNormalPolicy; the actor itself is the old path
    sac_module.TanhNormalPolicy = TanhNormalPolicy if lean else (lambda actor: actor)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            trainer = SACTrainer(config, tmp, progress=False)
            rounds, train_round = [], trainer.train_round

            def timed_round():
                before, start = trainer.num_updates, time.perf_counter()
                out = train_round()
                rounds.append((trainer.num_updates - before, time.perf_counter() - start))
                return out

            trainer.train_round = timed_round
            trainer.train()
    finally:
        sac_module.TanhNormalPolicy = TanhNormalPolicy
    first = next(i for i, (n, _) in enumerate(rounds) if n > 0)
    return sum(n for n, _ in rounds[first + 1 :]) / sum(dt for _, dt in rounds[first + 1 :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--envs", type=int, nargs="+", default=[8, 64, 256])
    parser.add_argument("--steps", type=int, default=25, help="env steps per env and round")
    parser.add_argument("--frames", type=int, default=20000, help="timed frames per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--loop", action="store_true", help="also time the SAC training loop")
    parser.add_argument("--loop-frames", type=int, default=8000)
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
    if args.loop:
        rates = {True: [], False: []}
        for _ in range(2):
            for lean in (False, True):
                rates[lean].append(loop_rate(lean, args.loop_frames, args.threads))
        a, b = statistics.median(rates[False]), statistics.median(rates[True])
        print(f"SAC loop (m 512, batch 256, 8 envs), updates/s after the first round: collecting "
              f"with the actor {a:.0f}, with TanhNormalPolicy {b:.0f} ({b / a:.2f}x); "
              f"runs: {[round(r) for r in rates[False]]} / {[round(r) for r in rates[True]]}")  # fmt: skip


if __name__ == "__main__":
    main()
