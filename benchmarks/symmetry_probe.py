"""Probe (issue 11): a critic and an actor that respect the system's reflection symmetry.

Each built-in system is symmetric under a reflection about its goal: a state map ``R`` and an
action map ``G`` with ``f(R s, G a) = R f(s, a)``, ``r(R s, G a) = r(s, a)`` and the noise
invariant (pendulum and cart-pole: every angle, position and velocity negated, the force
negated; pendubot: ``theta1 -> pi - theta1``, the rest negated; drone: the horizontal
coordinates and the attitude negated, the two rotors swapped). On the observation the
reflection is a sign flip ``D``. Then ``V*(R s) = V*(s)``, so ``V*`` lies in the invariant part of
the features' span, and an optimal policy can be taken equivariant, ``pi(R s) = G pi(s)``; at the
goal (``R x* = x*``) the deterministic action is then the goal's own for one-dimensional actions.

- ``--critic``: features ``psi(z) + psi(D z)``, the group-averaged kernel
  ``k(x, y) + k(x, D y)`` (positive definite; ``k(Dx, Dy) = k(x, y)`` for the per-coordinate
  Gaussian), so ``Q(R s, G a) = Q(s, a)`` for every head;
- ``--actor``: the actor's network ``h`` replaced by ``(h(o) + G h(D o)) / 2`` on the location and
  ``(h(o) + P h(D o)) / 2`` on the log-scale (``P`` the permutation part of ``G``).

A diagnostic, not a library option: the trainer's ``make_features`` and ``make_actor`` are
replaced in this process.

    python benchmarks/symmetry_probe.py --critic --actor -- train --system cartpole ...
"""

from __future__ import annotations

import argparse
import math
import sys

import torch
from torch import nn

import sdec_trl.training.sac as sac_module
from sdec_trl.cli import main as cli_main
from sdec_trl.transforms import SpectralFeatures

#: ``name -> (state map, observation signs, action permutation, action sign)``
REFLECTIONS = {
    "pendulum": (lambda x: -x, [1, -1, -1], [0], -1.0),
    "cartpole": (lambda x: -x, [-1, -1, 1, -1, -1], [0], -1.0),
    "pendubot": (
        lambda x: torch.stack([math.pi - x[..., 0], -x[..., 1], -x[..., 2], -x[..., 3]], -1),
        [-1, 1, 1, -1, -1, -1],
        [0],
        -1.0,
    ),
    "quadrotor2d": (
        lambda x: x * x.new_tensor([-1, -1, 1, 1, -1, -1]),
        [-1, -1, 1, 1, 1, -1, -1],
        [1, 0],
        1.0,
    ),
}


# item 4's balance task (benchmarks/lq_precision.py): the pendulum's dynamics and reflection
for _name in ("pendulum_balance", "lq_precision:pendulum_balance"):
    REFLECTIONS[_name] = REFLECTIONS["pendulum"]


def check_symmetry(system, name: str, n: int = 512) -> None:
    """Asserts ``obs(f(R s, G a)) = D obs(f(s, a))`` and ``r(R s, G a) = r(s, a)``."""
    state_map, signs, perm, sign = REFLECTIONS[name]
    gen = torch.Generator().manual_seed(0)
    s = system.sample_initial_state(n, gen, dtype=torch.float64)
    s = s + 0.5 * torch.randn(s.shape, generator=gen, dtype=torch.float64)
    low, high = system.action_low.double(), system.action_high.double()
    a = low + (high - low) * torch.rand(n, system.action_dim, generator=gen, dtype=torch.float64)
    ga = sign * a[..., perm]
    d = torch.tensor(signs, dtype=torch.float64)
    z = system.observe(system.dynamics(s, a))
    zr = system.observe(system.dynamics(state_map(s), ga))
    torch.testing.assert_close(zr, d * z)
    torch.testing.assert_close(system.reward(state_map(s), ga), system.reward(s, a))


class SymmetricFeatures(SpectralFeatures):
    """``psi(z) + psi(D z)`` of a feature transform ``psi``."""

    def __init__(self, inner: SpectralFeatures, signs) -> None:
        super().__init__(
            inner.system, inner.num_features, bandwidth=inner.bandwidth, alpha=0.0, seed=inner.seed
        )
        self.inner = inner
        self.register_buffer("signs", torch.tensor(signs, dtype=torch.float32))

    def feature_map(self, z: torch.Tensor) -> torch.Tensor:
        return self.inner.feature_map(z) + self.inner.feature_map(z * self.signs.to(z.dtype))

    def _feature_dtype(self) -> torch.dtype:
        return self.inner._feature_dtype()


class EquivariantNet(nn.Module):
    """``(h(o) + G h(D o)) / 2`` on the location half of ``h``'s output, ``(h(o) + P h(D o)) / 2``
    on the log-scale half."""

    def __init__(self, net: nn.Module, signs, perm, sign: float) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("signs", torch.tensor(signs, dtype=torch.float32))
        self.perm = list(perm)
        self.sign = float(sign)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(obs)
        mirrored = self.net(obs * self.signs)
        k = len(self.perm)
        loc = (out[..., :k] + self.sign * mirrored[..., :k][..., self.perm]) / 2
        raw = (out[..., k:] + mirrored[..., k:][..., self.perm]) / 2
        return torch.cat([loc, raw], -1)


def main() -> int:
    argv = sys.argv[1:]
    if "--" not in argv:
        raise SystemExit("usage: symmetry_probe.py [--critic] [--actor] -- <sdec-trl arguments>")
    split = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--critic", action="store_true")
    p.add_argument("--actor", action="store_true")
    args = p.parse_args(argv[:split])
    make_features, make_actor = sac_module.make_features, sac_module.make_actor

    def symmetric_features(config, system, num_features=None):
        check_symmetry(system, config.system)
        return SymmetricFeatures(
            make_features(config, system, num_features=num_features),
            REFLECTIONS[config.system][1],
        )

    def equivariant_actor(system, **kwargs):
        actor = make_actor(system, **kwargs)
        _, signs, perm, sign = REFLECTIONS[system.name]
        net = actor.module[0].module
        net[0] = EquivariantNet(net[0], signs, perm, sign).to(next(net.parameters()).device)
        return actor

    if args.critic:
        sac_module.make_features = symmetric_features
    if args.actor:
        sac_module.make_actor = equivariant_actor
    return cli_main(argv[split + 1 :])


if __name__ == "__main__":
    raise SystemExit(main())
