"""Can the critic's features hold the LQ answer? (issue #11, RESULTS finding 8)

On the double integrator of ``benchmarks/lq_precision.py`` the optimal discounted Q is known:
``Q*(s, a) = r(s, a) + gamma E[V*(f(s, a) + eps)]`` with ``V*(x) = -x^T P x - const`` from the
discounted Riccati equation. This script fits the critic's head by exact ridge least squares
to ``(Q* - r) / gamma`` on the critic's own features ``LayerNorm(psi(f(s, a)))`` (no bootstrap,
no actor: the representation alone), then prints the fit's RMS and the greedy action of the
fitted Q on a 401-point action grid at three states beside LQR's. If these agree, a trained
policy's offset at the goal comes from the fitting loop, not from the features.

    python benchmarks/lq_representation.py [--samples 20000] [--seed 0]
"""

import argparse

import torch
from lq_precision import DT, double_integrator

from sdec_trl.baselines.lqr import solve_dare
from sdec_trl.transforms import RandomFourierFeatures

F64 = torch.float64
STATES = ([0.0, 0.0], [0.3, 0.0], [0.0, 0.15])


def layer_normed(features, s, a):
    psi, _ = features.embed(s.float(), a.float())
    return torch.nn.functional.layer_norm(psi, (psi.shape[-1],)).to(F64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sigma", type=float, default=0.5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    system = double_integrator(args.sigma)
    gamma = system.gamma
    A = torch.tensor([[1.0, DT], [0.0, 1.0]], dtype=F64)
    B = torch.tensor([[DT * DT], [DT]], dtype=F64)
    Qc, Rc = torch.diag(torch.tensor([1.0, 0.1], dtype=F64)), torch.tensor([[0.5]], dtype=F64)
    P = solve_dare(A * gamma**0.5, B * gamma**0.5, Qc, Rc)  # the discounted problem
    K = torch.linalg.solve(Rc + gamma * B.T @ P @ B, gamma * B.T @ P @ A)
    W = torch.diag(system.noise_std.to(F64) ** 2)
    const = gamma * torch.trace(P @ W) / (1 - gamma)  # V*(x) = -x^T P x - const

    n = args.samples
    s = (2 * torch.rand(n, 2, dtype=F64) - 1) * torch.tensor([0.6, 0.4], dtype=F64)
    a = (-(s @ K.T) + 0.3 * torch.randn(n, 1, dtype=F64)).clamp(-1.0, 1.0)
    fsa = s @ A.T + a @ B.T
    target = -(fsa @ P * fsa).sum(-1) - torch.trace(P @ W) - const  # E V*(f(s, a) + eps)
    grid = torch.linspace(-1.0, 1.0, 401, dtype=F64)[:, None]
    lqr = [float(-(torch.tensor([x], dtype=F64) @ K.T)) for x in STATES]
    print(f"LQR gain K = {K.flatten().tolist()}; greedy actions at {list(STATES)}: "
          + ", ".join(f"{u:+.3f}" for u in lqr))  # fmt: skip
    print("features                ridge   fit RMS   (target std)   greedy actions")
    for bandwidth, m in ((1.0, 512), (1.0, 2048), (0.5, 2048), (0.1, 512)):
        features = RandomFourierFeatures(system, m, bandwidth=bandwidth, seed=1)
        X = torch.cat([layer_normed(features, s, a), torch.ones(n, 1, dtype=F64)], 1)
        for ridge in (1e-6, 1e-3):
            penalty = ridge * torch.eye(m + 1, dtype=F64)
            penalty[-1, -1] = 0.0  # the bias is not penalised
            w = torch.linalg.solve(X.T @ X / n + penalty, X.T @ target / n)
            rms = float((X @ w - target).pow(2).mean().sqrt())
            greedy = []
            for x in STATES:
                xs = torch.tensor([x], dtype=F64).expand(grid.shape[0], 2)
                Xg = torch.cat(
                    [layer_normed(features, xs, grid), torch.ones(len(grid), 1, dtype=F64)], 1
                )
                q = system.reward(xs, grid).to(F64) + gamma * (Xg @ w)
                greedy.append(float(grid[q.argmax(), 0]))
            print(
                f"{m:5d} rff, bandwidth {bandwidth:<4g} {ridge:6.0e}  {rms:.2e}  ({float(target.std()):.2f})"
                f"        " + " / ".join(f"{u:+.3f}" for u in greedy)
            )  # fmt: skip


if __name__ == "__main__":
    main()
