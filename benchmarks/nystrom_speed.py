"""Nystrom features: subnormal kernel values and the distance kernel, before and now (issue 15).

The Gaussian kernel of a sampled next state against far landmarks underflows: ``exp(-u)`` for
``u`` past 87 is a subnormal float32, and a CPU's matrix product slows by an order of magnitude
on subnormal operands. ``gaussian_kernel`` now returns exactly 0 below ``sqrt(tiny)``
(``underflow_cutoff``), and ``squared_distances`` forms ``|x - y|^2`` in one product (the
compiled kernel that also summed ``|y|^2`` from the d-strided landmarks ran scalar). This
script measures, in one process with the variants interleaved in blocks (so the machine's
drift cancels in the ratios):

1. the projection ``k(z, X) @ P`` of the Nystrom features alone, on next states of a replay
   buffer of the noisy system: the kernel as computed before (plain ``exp``), now, and a random
   matrix of the same shape (the GEMM's speed on normal numbers);
2. the SAC update (the trainer's compiled ``FusedUpdate``) with Nystrom features as before
   (both changes undone) and now, and with random features of the same count, at the
   pendulum's default (m = 512, batch 256) and the drone's recipe (m = 512 landmarks and
   features, batch 1024).

    python benchmarks/nystrom_speed.py [--threads 1] [--blocks 5] [--updates 10]
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fused_heads import replay, update_for

from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures, kernels

SETTINGS = [("pendulum", 512, 256), ("quadrotor2d", 512, 1024)]


def gaussian_kernel_before(x, y, bandwidth):
    """The kernel as it was before (2026-12-16): ``|x|^2 + |y|^2 - 2 x.y`` with ``|y|^2``
    summed inside the compiled ``[B, n]`` kernel, then a plain ``exp`` (no cutoff)."""
    xx = (x * x).sum(-1, keepdim=True)
    yy = (y * y).sum(-1).unsqueeze(-2)
    sq = (xx + yy - 2.0 * (x @ y.transpose(-1, -2))).clamp_min(0.0)
    return torch.exp(sq * (-0.5 / bandwidth**2))


@contextlib.contextmanager
def as_before(active: bool):
    if not active:
        yield
        return
    saved = kernels.gaussian_kernel
    kernels.gaussian_kernel = gaussian_kernel_before
    try:
        yield
    finally:
        kernels.gaussian_kernel = saved


def timed(fn, reps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1e3


def projection(name: str, m: int, batch: int, blocks: int) -> None:
    env, rb = replay(name)
    features = NystromFeatures(env.system, m, num_landmarks=m, seed=0)
    td = rb.sample(batch)
    z = features.next_point(td["state"], td["action"])
    P = features.projection
    with as_before(True):
        plain = features.gram(z, features.landmarks).contiguous()
    cut = features.gram(z, features.landmarks).contiguous()
    tiny = torch.finfo(plain.dtype).tiny
    sub = ((plain > 0) & (plain < tiny)).float().mean().item()
    rand = torch.randn_like(plain)
    times = {"before": [], "now": [], "random": []}
    for _ in range(blocks):
        for key, k in (("before", plain), ("now", cut), ("random", rand)):
            k @ P
            times[key].append(timed(lambda k=k: k @ P, 10))
    med = {k: statistics.median(v) for k, v in times.items()}
    err = (plain - cut).abs().max().item()
    print(
        f"{name:12s} [{batch} x {m}] @ [{m} x {m}]: subnormal kernel entries {sub:.1%}; "
        f"before {med['before']:.2f} ms, now {med['now']:.2f} ms, random "
        f"{med['random']:.2f} ms; before / now {med['before'] / med['now']:.1f}x; "
        f"max |kernel change| {err:.1e} (rounding of the distances, the cutoff)"
    )


def updates(name: str, m: int, batch: int, blocks: int, reps: int) -> None:
    env, rb = replay(name)
    variants = {
        "nystrom, before": (True, NystromFeatures(env.system, m, num_landmarks=m, seed=0)),
        "nystrom, now": (False, NystromFeatures(env.system, m, num_landmarks=m, seed=0)),
        "random features": (False, RandomFourierFeatures(env.system, m, seed=0)),
    }
    built = {}
    for key, (plain, features) in variants.items():
        with as_before(plain):
            update = update_for(env.system, features)
            keys = update.objective.in_keys
            for _ in range(3):
                update(rb.sample(batch).select(*keys))
        built[key] = (plain, update, keys)
    times = {key: [] for key in built}
    for _ in range(blocks):
        for key, (plain, update, keys) in built.items():
            samples = [rb.sample(batch).select(*keys) for _ in range(reps)]
            it = iter(samples)
            with as_before(plain):
                times[key].append(timed(lambda u=update, it=it: u(next(it)), reps))
    med = {k: statistics.median(v) for k, v in times.items()}
    base = med["nystrom, now"]
    parts = ", ".join(f"{k} {v:.1f} ms ({v / base:.2f}x)" for k, v in med.items())
    print(f"{name:12s} m = {m}, batch {batch}, one SAC update: {parts}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--blocks", type=int, default=5)
    parser.add_argument("--updates", type=int, default=10, help="updates per block")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# torch {torch.__version__}, {args.threads} thread(s), medians of {args.blocks} blocks")
    for name, m, batch in SETTINGS:
        projection(name, m, batch, args.blocks)
    for name, m, batch in SETTINGS:
        updates(name, m, batch, args.blocks, args.updates)


if __name__ == "__main__":
    main()
