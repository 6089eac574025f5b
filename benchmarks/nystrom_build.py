"""Nystrom build: the checked randomized eigensolver against the fixed two-pass one, side by side.

For each case (a system's landmark box, ``n`` landmarks, ``m`` features) it builds the float64
Gram matrix once and times, interleaved over ``--repeats`` rounds, the previous default (two
passes of subspace iteration, unchecked: ``power_iterations=2``) and the default now (passes
until the Ritz residuals are within ``tol * lambda_k``, falling back to ``eigh`` where the
spectrum decays too slowly), and prints for each the largest Ritz residual over ``lambda_k``
and, with ``--exact``, the largest eigenvalue error against ``torch.linalg.eigh`` (slow at
``n = 8192``: minutes) and what each solver changes in the Nystrom kernel
``k^(z, z') = k(z, X) U L^-1 U^T k(X, z')`` against the exact eigenpairs' on 1,000 x 1,000
points drawn in the box, beside the exact truncation's own error ``|k - k^|``. The last column is the whole ``NystromFeatures(...)`` build with its
defaults (landmarks, Gram matrix, eigenpairs, projection), the figure issue 15 item 3 sets.

    python benchmarks/nystrom_build.py [--threads 2] [--repeats 3] [--exact]
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch

from sdec_trl import make_system
from sdec_trl.transforms import NystromFeatures
from sdec_trl.transforms.kernels import top_eigenpairs

CASES = [("pendulum", 8192, 512), ("pendulum", 8192, 2048), ("quadrotor2d", 4096, 512)]


def _residual(gram, vals, vecs) -> float:
    return float((gram @ vecs - vecs * vals).norm(dim=0).max() / vals[-1].abs())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--exact", action="store_true", help="eigenvalue errors against eigh")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# {args.threads} thread(s), torch {torch.__version__}; median seconds of "
          f"{args.repeats} interleaved rounds; residual = max_i |A u_i - l_i u_i| / l_m")  # fmt: skip
    head = (
        f"{'system':12s} {'n':>5s} {'m':>5s}  {'2 passes (s)':>12s} {'resid':>8s} {'err':>8s}"
        f"  {'checked (s)':>11s} {'resid':>8s} {'err':>8s}  {'ratio':>6s}  {'build (s)':>9s}"
    )
    print(head)
    for name, n, m in CASES:
        system = make_system(name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the floored-eigenvalue warning of m = 2048
            feats = NystromFeatures(system, m, num_landmarks=n, seed=0)
            x = feats.landmarks.double()
            gram = feats.gram(x, x)
            solvers = {
                "fixed": lambda g, m=m: top_eigenpairs(
                    g, m, method="randomized", power_iterations=2, generator=g_seed()
                ),
                "checked": lambda g, m=m: top_eigenpairs(
                    g, m, floor=1e-7, generator=g_seed()
                ),
            }  # fmt: skip
            times = {k: [] for k in solvers}
            builds, out = [], {}
            for _ in range(args.repeats):
                for key, solve in solvers.items():
                    t0 = time.perf_counter()
                    out[key] = solve(gram)
                    times[key].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                NystromFeatures(system, m, num_landmarks=n, seed=0)
                builds.append(time.perf_counter() - t0)
            exact = None
            if args.exact:
                exact_pairs = top_eigenpairs(gram, m, method="exact")
                exact = exact_pairs[0]
                kernel = _kernel_changes(feats, system, x, exact_pairs, out)
        cells = []
        for key in solvers:
            vals, vecs = out[key]
            err = (
                f"{float(((vals - exact).abs() / exact[0]).max()):8.1e}" if exact is not None else f"{'':>8s}"
            )  # fmt: skip
            cells.append(
                (torch.tensor(times[key]).median().item(), _residual(gram, vals, vecs), err)
            )
        (tf, rf, ef), (tc, rc, ec) = cells
        build = torch.tensor(builds).median().item()
        print(
            f"{name:12s} {n:5d} {m:5d}  {tf:12.2f} {rf:8.1e} {ef}  {tc:11.2f} {rc:8.1e} {ec}"
            f"  {tf / tc:5.2f}x  {build:9.2f}"
        )
        if args.exact:
            print(f"{'':12s} kernel: exact truncation's error {kernel['truncation']:.1e}; change "
                  f"against the exact eigenpairs' kernel: 2 passes {kernel['fixed']:.1e}, "
                  f"checked {kernel['checked']:.1e}")  # fmt: skip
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
