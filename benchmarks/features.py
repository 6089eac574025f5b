"""Throughput of the spectral features and build time of the Nystrom features.

Feature throughput: samples per second of phi(s, a) = [psi(obs(f(s, a))), r(s, a)] on a batch of
1024 pendulum (state, action) pairs, forward only and forward + backward to the action (what an
actor update needs), for m = 512 and m = 4096. Nystrom build: landmarks, the float64 Gram matrix
and its top-m eigenpairs, for 2048 and 8192 landmarks.

    python benchmarks/features.py [--threads 2] [--batch 1024]
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch

from sdec_trl import make_system
from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures


def rate(fn, batch, min_time=1.0):
    fn()  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_time:
        fn()
        n += 1
    return n * batch / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1024)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    system = make_system("pendulum", sigma=1.0)
    gen = torch.Generator().manual_seed(0)
    state = system.sample_initial_state(args.batch, gen)
    action = torch.rand(args.batch, 1, generator=gen) * 4 - 2
    print(f"# pendulum, batch {args.batch}, {args.threads} thread(s), torch {torch.__version__}")

    print("\n## Nystrom build time (float64 Gram matrix + top-m eigenpairs)")
    print(f"{'landmarks':>9s} {'m':>6s} {'solver':>10s} {'build (s)':>10s} {'floored':>8s}")
    built = {}
    for n, m in [(2048, 512), (8192, 512), (8192, 2048)]:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            feats = NystromFeatures(system, m, num_landmarks=n, seed=0)
        elapsed = time.perf_counter() - t0
        solver = "exact" if (n <= 2048 or 2 * (m + max(32, m // 2)) > n) else "randomized"
        print(f"{n:9d} {m:6d} {solver:>10s} {elapsed:10.2f} {feats.num_floored:8d}")
        built[(n, m)] = feats

    print("\n## Feature throughput (samples / s)")
    print(f"{'features':28s} {'forward':>12s} {'fwd + bwd':>12s}")
    candidates = [
        ("random Fourier, m=512", RandomFourierFeatures(system, 512, seed=0)),
        ("random Fourier, m=4096", RandomFourierFeatures(system, 4096, seed=0)),
        ("Nystrom n=2048, m=512", built[(2048, 512)]),
        ("Nystrom n=8192, m=512", built[(8192, 512)]),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        big = NystromFeatures(system, 4096, num_landmarks=4096, seed=0)
        candidates.append(("Nystrom n=4096, m=4096", big))
    for name, feats in candidates:

        def forward(feats=feats):
            with torch.no_grad():
                feats.phi(state, action)

        def backward(feats=feats):
            a = action.clone().requires_grad_(True)
            feats.phi(state, a).sum().backward()

        print(f"{name:28s} {rate(forward, args.batch):12.3g} {rate(backward, args.batch):12.3g}")


if __name__ == "__main__":
    main()
