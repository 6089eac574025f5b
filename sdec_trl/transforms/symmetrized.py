"""Spectral features averaged over a system's reflection: a critic with ``Q(R s, G a) = Q(s, a)``.

With a reflection symmetry of the control problem (:class:`~sdec_trl.systems.Reflection`:
``f(R s, G a) = R f(s, a)``, ``r(R s, G a) = r(s, a)``, the noise invariant), the transition
kernel is invariant and so are ``V*`` and ``Q*``. The features ``psi(z) + psi(D z)`` of the
point ``z = obs(f(s, a))`` (``D`` the reflection on the observation) span exactly the invariant
part of ``psi``'s span (the group average of Lemma "Bochner linear representation" /
"Mercer linear representation"): every linear critic on them is invariant by construction,
and ``V*`` lies in that part, so nothing the critic needs is lost.
"""

from __future__ import annotations

import torch

from sdec_trl.systems import Reflection
from sdec_trl.transforms.spectral import SpectralFeatures

__all__ = ["SymmetrizedFeatures"]


class SymmetrizedFeatures(SpectralFeatures):
    r"""The group-averaged features ``psi_R(z) = psi(z) + psi(D z)`` of a feature transform.

    For a kernel with ``k(D x, D y) = k(x, y)`` (the per-coordinate Gaussian, any ``alpha``),
    the features reproduce the invariant kernel

    .. math::

        k_R(x, y) = 2 \big(k(x, y) + k(x, D y)\big)
        \quad\text{(random features: } (2/m)\, \psi_R(x)^\top \psi_R(y) \to k_R(x, y)\text{)},

    positive definite, with ``k_R(D x, y) = k_R(x, y)``. Then ``phi(R s, G a) = phi(s, a)`` for
    the whole embedding ``[psi_R(obs(f(s, a))), r(s, a)]``: a critic linear in it satisfies
    ``Q(R s, G a) = Q(s, a)`` exactly, whatever its weights. ``psi`` is evaluated twice per
    point.

    Args:
        features (SpectralFeatures): the features ``psi`` to average
            (:class:`RandomFourierFeatures` or :class:`NystromFeatures`); their system, keys and
            ``append_reward`` are kept.
        reflection (Reflection, optional): the symmetry. Defaults to the system's own
            (``features.system.reflection``); a system without one is refused.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.transforms import RandomFourierFeatures, SymmetrizedFeatures
        >>> system = make_system("pendulum")
        >>> phi = SymmetrizedFeatures(RandomFourierFeatures(system, 64, bandwidth=1.0,
        ...                                                 alpha=0.0, seed=0))
        >>> s, a = torch.tensor([[0.3, -1.0]]), torch.tensor([[0.5]])
        >>> mirror = system.reflection
        >>> torch.allclose(phi.phi(s, a), phi.phi(mirror.state_map(s), mirror.action_map(a)))
        True
    """

    def __init__(self, features: SpectralFeatures, reflection: Reflection | None = None) -> None:
        if not isinstance(features, SpectralFeatures):
            raise ValueError(
                f"features must be a SpectralFeatures transform, got {type(features).__name__}."
            )
        system = features.system
        reflection = system.reflection if reflection is None else reflection
        if reflection is None:
            raise ValueError(
                f"system {system.name!r} has no reflection: give one (reflection=Reflection(...)"
                ", or ControlSystem(reflection=...)) to symmetrize its features."
            )
        if not isinstance(reflection, Reflection):
            raise ValueError(
                f"reflection must be a sdec_trl.systems.Reflection, got {type(reflection).__name__}."
            )
        if reflection is not system.reflection:
            reflection.check(system)
        super().__init__(
            system,
            features.num_features,
            bandwidth=features.bandwidth,
            alpha=features.alpha,
            seed=features.seed,
            in_keys=features.in_keys,
            out_keys=features.out_keys,
            append_reward=features.append_reward,
        )
        self.inner = features
        self.reflection = reflection
        self.register_buffer(
            "signs", torch.tensor(reflection.observation_signs, dtype=torch.float32)
        )

    def standardize(self, z: torch.Tensor) -> torch.Tensor:
        return self.inner.standardize(z)

    def reflect(self, z: torch.Tensor) -> torch.Tensor:
        """``D z``: the reflection of points ``z`` ``[*B, obs_dim]``."""
        return z * self.signs.to(z.dtype)

    def feature_map(self, z: torch.Tensor) -> torch.Tensor:
        """``psi(z) + psi(D z)`` on points ``z`` of shape ``[*B, obs_dim]`` -> ``[*B, m]``."""
        return self.inner.feature_map(z) + self.inner.feature_map(self.reflect(z))

    def coverage_box(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        return self.inner.coverage_box()

    def _point_diagnostics(self, z: torch.Tensor) -> dict[str, float]:
        return self.inner._point_diagnostics(z)

    def _feature_dtype(self) -> torch.dtype:
        return self.inner._feature_dtype()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.inner!r})"
