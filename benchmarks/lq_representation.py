"""Can the critic's features hold the LQ answer? (issue #11, RESULTS finding 8)

On the double integrator of ``benchmarks/lq_precision.py`` the optimal discounted Q is known:
``Q*(s, a) = r(s, a) + gamma E[V*(f(s, a) + eps)]`` with ``V*(x) = -x^T P x - const`` from the
discounted Riccati equation. This script fits the critic's head by exact ridge least squares
to ``(Q* - r) / gamma`` on the critic's own features ``LayerNorm(psi(f(s, a)))`` (no bootstrap,
no actor: the representation alone), then prints the fit's RMS and the greedy action of the
fitted Q on a 401-point action grid at three states beside LQR's; then the same fit on wider
state boxes (as a replay buffer spreads) with and without the LayerNorm. If these agree, a trained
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


def raw(features, s, a):
    """The features without the LayerNorm, at unit scale per coordinate (``sqrt(m) psi``)."""
    psi, _ = features.embed(s.float(), a.float())
    return (psi * psi.shape[-1] ** 0.5).to(F64)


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

    def samples(box):
        n = args.samples
        s = (2 * torch.rand(n, 2, dtype=F64) - 1) * torch.tensor(box, dtype=F64)
        a = (-(s @ K.T) + 0.3 * torch.randn(n, 1, dtype=F64)).clamp(-1.0, 1.0)
        fsa = s @ A.T + a @ B.T
        return s, a, -(fsa @ P * fsa).sum(-1) - torch.trace(P @ W) - const  # E V*(f + eps)

    grid = torch.linspace(-1.0, 1.0, 401, dtype=F64)[:, None]

    def fit(embed, features, s, a, target, ridge):
        """Ridge fit of the head; returns (fit RMS, greedy actions at STATES)."""
        n, m = len(s), features.num_features
        X = torch.cat([embed(features, s, a), torch.ones(n, 1, dtype=F64)], 1)
        penalty = ridge * torch.eye(m + 1, dtype=F64)
        penalty[-1, -1] = 0.0  # the bias is not penalised
        w = torch.linalg.solve(X.T @ X / n + penalty, X.T @ target / n)
        greedy = []
        for x in STATES:
            xs = torch.tensor([x], dtype=F64).expand(grid.shape[0], 2)
            Xg = torch.cat([embed(features, xs, grid), torch.ones(len(grid), 1, dtype=F64)], 1)
            q = system.reward(xs, grid).to(F64) + gamma * (Xg @ w)
            greedy.append(float(grid[q.argmax(), 0]))
        return float((X @ w - target).pow(2).mean().sqrt()), greedy

    lqr = [float(-(torch.tensor([x], dtype=F64) @ K.T)) for x in STATES]
    print(f"LQR gain K = {K.flatten().tolist()}; greedy actions at {list(STATES)}: "
          + ", ".join(f"{u:+.3f}" for u in lqr))  # fmt: skip
    s, a, target = samples((0.6, 0.4))
    print("features                ridge   fit RMS   (target std)   greedy actions")
    for bandwidth, m in ((1.0, 512), (1.0, 2048), (0.5, 2048), (0.1, 512)):
        features = RandomFourierFeatures(system, m, bandwidth=bandwidth, seed=1)
        for ridge in (1e-6, 1e-3):
            rms, greedy = fit(layer_normed, features, s, a, target, ridge)
            print(
                f"{m:5d} rff, bandwidth {bandwidth:<4g} {ridge:6.0e}  {rms:.2e}  ({float(target.std()):.2f})"
                f"        " + " / ".join(f"{u:+.3f}" for u in greedy)
            )  # fmt: skip
    # the replay buffer spreads wider than the evaluation starts: the LayerNorm's per-sample
    # mean and std multiply the value, an error that grows with the values' range
    print("\nstates U(-box), ridge 1e-6, bandwidth 1: LayerNorm vs raw sqrt(m) psi")
    print("box          m     LayerNorm: RMS, greedy       raw: RMS, greedy        (target std)")
    for box in ((0.6, 0.4), (2.0, 1.0), (4.0, 2.0)):
        s, a, target = samples(box)
        for m in (512, 2048):
            features = RandomFourierFeatures(system, m, bandwidth=1.0, seed=1)
            cells = []
            for embed in (layer_normed, raw):
                rms, greedy = fit(embed, features, s, a, target, 1e-6)
                cells.append(f"{rms:.2e} " + "/".join(f"{u:+.3f}" for u in greedy))
            print(f"{box!s:12s} {m:5d}  {cells[0]}  {cells[1]}  ({float(target.std()):.1f})")


if __name__ == "__main__":
    main()
