"""SAC update throughput: where the time of an update goes, and the training loop's rate.

Part 1 (one update = minibatch sample + loss + backward + Adam + target update), side by side
in one process on the same data: TorchRL's stock ``SACLoss`` (its vmap over critic copies,
tensordict plumbing) and ``SpectralSACLoss`` on the same modules, eager, with the loss under
``torch.compile``, and as one compiled ``FusedUpdate`` (loss, gradients, Adam and the Polyak
update in one graph: what the trainer runs), with the spectral critic and with the MLP
baseline critic, for batch 256 / 1024 and m = 512 / 4096.

Part 2: the whole pipeline (Collector over 8 parallel envs, replay buffer, updates; one update
per environment step; evaluations excluded) in updates per second: over the whole run, and
after the first round of updates (which compiles the step: about 5 s with torch's on-disk
cache warm, more on a fresh machine).

    python benchmarks/sac_throughput.py [--threads 2] [--frames 8000] [--parts 12]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SACLoss, SoftUpdate

from sdec_trl import make_env
from sdec_trl.losses import SpectralSACLoss
from sdec_trl.modules import MLPCritic, SpectralCritic, make_actor
from sdec_trl.training import SACConfig, SACTrainer
from sdec_trl.training.fused_update import FusedUpdate
from sdec_trl.transforms import RandomFourierFeatures


def make_loss(system, kind: str, m: int, cls=SpectralSACLoss):
    if kind == "mlp":
        critic = TensorDictModule(
            MLPCritic(system.obs_dim, system.action_dim),
            in_keys=["observation", "action"],
            out_keys=["state_action_value"],
        )
    else:
        critic = TensorDictModule(
            SpectralCritic(RandomFourierFeatures(system, m, seed=0), normalize=True, scale=10.0),
            in_keys=["state", "action"],
            out_keys=["state_action_value"],
        )
    loss = cls(make_actor(system), critic, loss_function="l2", alpha_init=0.1)
    loss.make_value_estimator(gamma=0.99)
    return loss


def time_updates(loss, rb, batch, n, mode="eager") -> dict[str, float]:
    """Mean seconds per part of an update over ``n`` updates (after 10 unmeasured ones, which
    also absorb the compilation). ``mode``: ``"eager"``, ``"compiled"`` (the loss under
    torch.compile, then eager backward / Adam / SoftUpdate) or ``"fused"`` (one compiled
    FusedUpdate: its whole step is reported under "loss")."""
    keys = loss.in_keys if mode != "eager" else None
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4, fused=True)
    updater = SoftUpdate(loss, tau=0.005)
    terms = ["loss_actor", "loss_qvalue", "loss_alpha"]
    fused = FusedUpdate(loss, opt, terms, target_updater=updater) if mode == "fused" else None
    forward = torch.compile(loss) if mode == "compiled" else loss
    parts = {"sample": 0.0, "loss": 0.0, "backward": 0.0, "adam": 0.0, "target": 0.0}
    for i in range(n + 10):
        t0 = time.perf_counter()
        td = rb.sample(batch)
        if keys is not None:
            td = td.select(*keys)
        t1 = time.perf_counter()
        if fused is not None:
            fused(td)
            t2 = t3 = t4 = t5 = time.perf_counter()
        else:
            out = forward(td)
            total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            t2 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            total.backward()
            t3 = time.perf_counter()
            opt.step()
            t4 = time.perf_counter()
            updater.step()
            t5 = time.perf_counter()
        if i >= 10:
            for key, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                parts[key] += dt / n
    parts["total"] = sum(parts.values())
    return parts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--frames", type=int, default=8000)
    parser.add_argument("--parts", default="12", help="which parts to run: 1, 2 or 12")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = make_env("pendulum", num_envs=16, sigma=1.0, seed=0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000))
    rb.extend(env.rollout(200, break_when_any_done=False).reshape(-1))
    print(f"# pendulum, {args.threads} thread(s), torch {torch.__version__}")
    if "1" in args.parts:
        part1(env, rb, args)
    if "2" in args.parts:
        part2(args)


def part1(env, rb, args) -> None:
    print(
        "\n## Part 1: one update, ms (sample / loss / backward / Adam / target -> total, updates/s)"
    )
    for kind, m, batch in [
        ("rff", 512, 256),
        ("rff", 512, 1024),
        ("rff", 4096, 256),
        ("mlp", 0, 256),
        ("mlp", 0, 1024),
    ]:
        for name, cls, mode in (
            ("torchrl SACLoss", SACLoss, "eager"),
            ("SpectralSACLoss", SpectralSACLoss, "eager"),
            ("SpectralSACLoss compiled", SpectralSACLoss, "compiled"),
            ("FusedUpdate compiled", SpectralSACLoss, "fused"),
        ):
            loss = make_loss(env.system, kind, m, cls)
            p = time_updates(loss, rb, batch, args.updates, mode)
            label = f"{'spectral m=' + str(m) if kind == 'rff' else 'MLP critic':16s} B={batch:<5d} {name:24s}"
            print(
                f"{label} {p['sample'] * 1e3:5.2f} {p['loss'] * 1e3:6.2f} {p['backward'] * 1e3:6.2f} "
                f"{p['adam'] * 1e3:5.2f} {p['target'] * 1e3:5.2f} -> {p['total'] * 1e3:6.2f} ms "
                f"{1 / p['total']:6.0f}/s"
            )


def part2(args) -> None:
    print(
        "\n## Part 2: the training loop (collection included, evaluations excluded): the whole"
        "\n## run, the first round of updates (compilation), and the rounds after it"
    )
    for kind, m, batch in [
        ("rff", 512, 256),
        ("nystrom", 512, 256),
        ("rff", 512, 1024),
        ("rff", 4096, 256),
        ("mlp", 512, 256),
        ("mlp", 512, 1024),
    ]:
        config = SACConfig(
            system="pendulum",
            sigma=1.0,
            features=kind,
            num_features=m,
            batch_size=batch,
            total_steps=args.frames,
            warmup_steps=1000,
            eval_every=10 * args.frames,
            eval_episodes=1,
            threads=args.threads,
        )
        with tempfile.TemporaryDirectory() as tmp:
            trainer = SACTrainer(config, tmp, progress=False)
            rounds = []  # (updates, seconds) of each round, collection included
            train_round = trainer.train_round

            def timed_round(trainer=trainer, train_round=train_round, rounds=rounds):
                before, start = trainer.num_updates, time.perf_counter()
                out = train_round()
                rounds.append((trainer.num_updates - before, time.perf_counter() - start))
                return out

            trainer.train_round = timed_round
            summary = trainer.train()
        seconds = summary["elapsed_s"] - summary["eval_s"]
        first = next(i for i, (n, _) in enumerate(rounds) if n > 0)
        steady_updates = sum(n for n, _ in rounds[first + 1 :])
        steady_seconds = sum(dt for _, dt in rounds[first + 1 :])
        label = f"{kind} m={m}" if kind != "mlp" else "MLP critic"
        print(
            f"{label:16s} B={batch:<5d} {trainer.num_updates} updates, {summary['frames']} frames in "
            f"{seconds:6.1f} s: {trainer.num_updates / seconds:5.0f}/s; first update round "
            f"{rounds[first][1]:5.1f} s; after it {steady_updates / steady_seconds:5.0f} updates/s"
        )


if __name__ == "__main__":
    main()
