"""Probe (issue 11): random features with a second block of finer resolution about the goal.

The critic's features become ``[psi_broad(z), e(z) psi_fine(z)]``: ``psi_broad`` the run's own
random features, ``psi_fine`` random features of a narrower per-coordinate bandwidth, and
``e(z) = exp(-sum_k (z_k - z*_k)^2 / (2 rho_k^2))`` a Gaussian envelope about the goal's
observation ``z* = obs(target_state)`` (coordinates with ``rho_k = 0`` are left out of it).
Its kernel is ``k_broad(x, y) + e(x) e(y) k_fine(x, y)``, a sum of positive-definite kernels:
the value stays linear in the features (the paper's eq. ``q_linear``) and gains resolution
where the envelope is, near the goal, without high-frequency features everywhere else. A
diagnostic, not a library option: the trainer's ``make_features`` is replaced in this process.

    python benchmarks/goal_features_probe.py --fine-features 1024 \
        --fine-bandwidth 1 0.5 0.05 0.05 0.3 --envelope 0 0 0.3 0.3 1.5 -- \
        train --system cartpole --sigma 0 --features rff --steps 30000 ...
"""

from __future__ import annotations

import argparse
import math
import sys

import torch

import sdec_trl.training.sac as sac_module
from sdec_trl.cli import main as cli_main
from sdec_trl.transforms import RandomFourierFeatures, SpectralFeatures
from sdec_trl.transforms.random_fourier import fourier_argument


class GoalRefinedFeatures(SpectralFeatures):
    """``[psi_broad(z), e(z) psi_fine(z)]`` (see the module's docstring)."""

    def __init__(self, broad: RandomFourierFeatures, fine_features: int, fine_bandwidth, envelope):
        system = broad.system
        super().__init__(
            system,
            broad.num_features + fine_features,
            bandwidth=broad.bandwidth,
            alpha=0.0,
            seed=broad.seed + 17,
        )
        self.broad = broad
        gen = self._generator()
        d = system.obs_dim
        scale = torch.as_tensor(fine_bandwidth, dtype=torch.float64)
        omega = torch.randn(d, fine_features, generator=gen, dtype=torch.float64) / scale[:, None]
        phase = torch.rand(fine_features, generator=gen, dtype=torch.float64) * (2 * math.pi)
        self.register_buffer("fine_omega", omega.to(torch.float32))
        self.register_buffer("fine_phase", phase.to(torch.float32))
        rho = torch.as_tensor(envelope, dtype=torch.float64)
        inv = torch.where(rho > 0, 1.0 / (2 * rho.clamp_min(1e-12) ** 2), torch.zeros_like(rho))
        self.register_buffer("inv_two_rho2", inv.to(torch.float32))
        goal = system.observe(system.target_state.reshape(1, -1).to(torch.float64))[0]
        self.register_buffer("goal", goal.to(torch.float32))

    def feature_map(self, z: torch.Tensor) -> torch.Tensor:
        z = z.to(torch.float32)
        broad = self.broad.feature_map(z)
        envelope = torch.exp(-((z - self.goal) ** 2 * self.inv_two_rho2).sum(-1, keepdim=True))
        fine = fourier_argument(z, self.fine_omega, self.fine_phase).sin() * envelope
        return torch.cat([broad, fine], -1)

    def _feature_dtype(self) -> torch.dtype:
        return torch.float32


def main() -> int:
    argv = sys.argv[1:]
    if "--" not in argv:
        raise SystemExit("usage: goal_features_probe.py [probe options] -- <sdec-trl arguments>")
    split = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fine-features", type=int, required=True)
    p.add_argument("--fine-bandwidth", type=float, nargs="+", required=True)
    p.add_argument("--envelope", type=float, nargs="+", required=True)
    args = p.parse_args(argv[:split])
    original = sac_module.make_features

    def make_features(config, system, num_features=None):
        broad = original(config, system, num_features=num_features)
        return GoalRefinedFeatures(broad, args.fine_features, args.fine_bandwidth, args.envelope)

    sac_module.make_features = make_features
    return cli_main(argv[split + 1 :])


if __name__ == "__main__":
    raise SystemExit(main())
