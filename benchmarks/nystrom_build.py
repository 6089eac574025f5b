"""Nystrom build: the randomized eigensolvers side by side, with the machine's GEMM.

For each case (a system's landmark box, ``n`` landmarks, ``m`` features) it builds the float64
Gram matrix once and times, interleaved over ``--repeats`` rounds: two passes of subspace
iteration from a Gaussian sketch, unchecked (``power_iterations=2``, the default before
2026-12-17), the checked subspace iteration (passes until the Ritz residuals are within ``tol *
lambda_k``; the default from 2026-12-17 to 2026-12-22), and the checked block Krylov solver, the
default now (``"auto"``: blocks until the same test passes, falling back to ``eigh`` where the
spectrum decays too slowly). For
each it prints the largest Ritz residual over ``max(lambda_k, 1e-7 lambda_1)`` (the solver's own
test) and, with ``--exact``, the largest eigenvalue error against ``torch.linalg.eigh`` (slow at
``n = 8192``: minutes) and what each solver changes in the Nystrom kernel ``k^(z, z') = k(z, X)
U L^-1 U^T k(X, z')`` against the exact eigenpairs' on 1,000 x 1,000 points drawn in the box,
beside the exact truncation's own error ``|k - k^|``. The last figures are the whole
``NystromFeatures(...)`` build with its defaults (landmarks, Gram matrix, eigenpairs,
projection), the figure issue 15 item 3 sets, and every time in units of one float64 product
``[n, n] x [n, m + m / 2]`` timed in the same round (the solver's unit of work; the machine's
speed drifts from day to day, that ratio does not).

``--block-sizes 96 192`` adds rows of the Krylov solver with those blocks (the default is
``max(32, 3 m // 16)``). Each case also times one block's product ``[n, n] x [n, b]`` in the
two orientations (``A @ Q`` and the solver's ``(Q^T A^T)^T``).

    python benchmarks/nystrom_build.py [--threads 2] [--repeats 3] [--exact] [--block-sizes B ...]
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch

from sdec_trl import make_system
from sdec_trl.transforms import NystromFeatures
from sdec_trl.transforms.kernels import _times, top_eigenpairs

CASES = [("pendulum", 8192, 512), ("pendulum", 8192, 2048), ("quadrotor2d", 4096, 512)]
SOLVERS = {
    "2 passes": dict(method="randomized", power_iterations=2),
    "subspace, checked": dict(method="randomized", floor=1e-7),
    "krylov (default)": dict(floor=1e-7),
}


def _residual(gram, vals, vecs, floor: float = 1e-7) -> float:
    """The largest Ritz residual over ``max(lambda_m, floor * lambda_1)``, the solver's own test."""
    scale = torch.maximum(vals[-1].abs(), floor * vals[0].abs())
    return float((gram @ vecs - vecs * vals).norm(dim=0).max() / scale)


def _median(values) -> float:
    return torch.tensor(values).median().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--exact", action="store_true", help="eigenvalue errors against eigh")
    parser.add_argument("--block-sizes", type=int, nargs="*", default=[], help="Krylov blocks")
    args = parser.parse_args()
    solvers = dict(SOLVERS)
    for b in args.block_sizes:
        solvers[f"krylov, block {b}"] = dict(method="krylov", floor=1e-7, block_size=b)
    torch.set_num_threads(args.threads)
    print(f"# {args.threads} thread(s), torch {torch.__version__}; median seconds of "
          f"{args.repeats} interleaved rounds; resid = max_i |A u_i - l_i u_i| / max(l_m, 1e-7 l_1); "
          "GEMM = one float64 [n, n] x [n, 3m/2] product")  # fmt: skip
    for name, n, m in CASES:
        system = make_system(name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the floored-eigenvalue warning of m = 2048
            feats = NystromFeatures(system, m, num_landmarks=n, seed=0)
            x = feats.landmarks.double()
            gram = feats.gram(x, x)
            block = torch.randn(n, m + m // 2, dtype=torch.float64)
            narrow = torch.randn(n, max(32, 3 * m // 16), dtype=torch.float64)  # a Krylov block
            skinny = {"A @ Q": [], "(Q^T A^T)^T": []}
            times = {k: [] for k in solvers}
            builds, gemms, out = [], [], {}
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                gram @ block
                gemms.append(time.perf_counter() - t0)
                for key, product in (("A @ Q", torch.matmul), ("(Q^T A^T)^T", _times)):
                    t0 = time.perf_counter()
                    product(gram, narrow)
                    skinny[key].append(time.perf_counter() - t0)
                for key, options in solvers.items():
                    t0 = time.perf_counter()
                    out[key] = top_eigenpairs(gram, m, generator=g_seed(), **options)
                    times[key].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                NystromFeatures(system, m, num_landmarks=n, seed=0)
                builds.append(time.perf_counter() - t0)
            exact = None
            if args.exact:
                exact_pairs = top_eigenpairs(gram, m, method="exact")
                exact = exact_pairs[0]
                kernel = _kernel_changes(feats, system, x, exact_pairs, out)
        gemm, build = _median(gemms), _median(builds)
        print(f"{name} n = {n}, m = {m}: GEMM {gemm:.2f} s ({2 * n * n * block.shape[1] / gemm / 1e9:.0f} "
              f"GFLOP/s); whole build now {build:.2f} s = {build / gemm:.1f} GEMMs")  # fmt: skip
        flops = 2 * n * n * narrow.shape[1]
        print(f"  one Krylov block's product, [n, n] x [n, {narrow.shape[1]}]: " + ", ".join(
            f"{key} {flops / _median(t) / 1e9:.0f} GFLOP/s" for key, t in skinny.items()))  # fmt: skip
        for key in solvers:
            vals, vecs = out[key]
            err = ""
            if exact is not None:
                err = f", eigenvalue err {float(((vals - exact).abs() / exact[0]).max()):.1e}"
                err += f", kernel change {kernel[key]:.1e}"
            t = _median(times[key])
            print(f"  {key:18s} {t:6.2f} s = {t / gemm:4.1f} GEMMs, resid "
                  f"{_residual(gram, vals, vecs):.1e}{err}")  # fmt: skip
        if args.exact:
            print(f"  (the exact truncation's own kernel error {kernel['truncation']:.1e})")
    print("(err: max_i |l_i - l_i(eigh)| / l_1; the checked solver's tol is 0.01, floor 1e-7)")


def _kernel_changes(feats, system, x, exact_pairs, solved) -> dict:
    """Largest change of the Nystrom kernel on 1,000 x 1,000 box points against the exact
    eigenpairs' kernel, per solver, and the exact truncation's own largest error."""
    gen = torch.Generator().manual_seed(2)
    low, high = system.observation_low.double(), system.observation_high.double()
    z = low + (high - low) * torch.rand(2000, low.numel(), generator=gen, dtype=torch.float64)
    k_zx, k_zz = feats.gram(z, x), feats.gram(z[:1000], z[1000:])

    def kernel(pairs):
        vals, vecs = pairs
        psi = k_zx @ (vecs / vals.clamp_min(1e-7 * vals[0]).sqrt())
        return psi[:1000] @ psi[1000:].T

    reference = kernel(exact_pairs)
    out = {key: float((kernel(pairs) - reference).abs().max()) for key, pairs in solved.items()}
    out["truncation"] = float((k_zz - reference).abs().max())
    return out


def g_seed() -> torch.Generator:
    return torch.Generator().manual_seed(1)


if __name__ == "__main__":
    main()
