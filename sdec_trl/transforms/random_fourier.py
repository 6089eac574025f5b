"""Random Fourier features: the Bochner truncation ``psi_rf`` (Algorithm 2, eq. ``alg_phi_rf_defn``)."""

from __future__ import annotations

import math

import torch

from sdec_trl.systems import ControlSystem
from sdec_trl.transforms.kernels import feature_scale, needs_graph
from sdec_trl.transforms.spectral import SpectralFeatures

__all__ = ["RandomFourierFeatures"]

# widest obs(f(s, a)) whose projection is unrolled under torch.compile (see feature_map)
_UNROLL_MAX_WIDTH = 16


def fourier_argument(z: torch.Tensor, omega: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """``omega^T z + phase + pi / 2``, ``[*B, d] -> [*B, m]``: its sine is the random feature
    ``cos(omega^T z + phase)`` (torch's CPU sine is several times faster than its cosine).

    Under ``torch.compile`` the product, whose inner dimension ``d`` is tiny, is written as
    ``d`` multiply-adds, which inductor fuses with the sine and what follows instead of writing
    ``[B, m]`` from a GEMM that is all memory traffic (8% of a compiled SAC update, m = 512).
    """
    d = z.shape[-1]
    if torch.compiler.is_compiling() and d <= _UNROLL_MAX_WIDTH:
        arg = phase + 0.5 * math.pi
        for k in range(d):
            arg = arg + z[..., k : k + 1] * omega[k]
        return arg
    arg = torch.addmm(phase + 0.5 * math.pi, z.reshape(-1, d), omega)
    return arg.reshape(*z.shape[:-1], omega.shape[-1])


class RandomFourierFeatures(SpectralFeatures):
    r"""Random Fourier spectral dynamics embedding ``phi_rf(s, a) = [psi_rf(s, a), r(s, a)]``.

    The finite truncation of Lemma "Bochner linear representation" (paper, Algorithm 2,
    eq. ``alg_phi_rf_defn``): with ``z = obs(f(s, a))`` of width ``d``,
    ``omega_i ~ N(0, bandwidth^-2 I_d)`` and ``b_i ~ U[0, 2 pi]`` (``i = 1..m``),

    .. math::

        \psi_i(s, a) = \frac{g_\alpha(z)}{\alpha^d}
            \cos\Big(\frac{\omega_i^\top z}{\sqrt{1 - \alpha^2}} + b_i\Big),
        \qquad g_\alpha(z) = \exp\Big(\frac{\alpha^2 |z|^2}{2 (1 - \alpha^2)\, \mathrm{bw}^2}\Big),

    and ``psi_i = cos(omega_i^T z + b_i)`` for ``alpha = 0``. Then
    ``(2/m) psi(x)^T psi(y) -> exp(-|x - y|^2 / (2 bw^2))`` for ``alpha = 0`` (Rahimi and Recht),
    and ``(2/m) sum_i psi_i(s, a) mu_i(s')`` with ``mu_i(s') = p_alpha(s') cos(sqrt(1 - alpha^2)
    omega_i^T s' + b_i)`` converges to the Gaussian transition density ``P(s' | s, a)``.

    The scale ``g_alpha / alpha^d`` is computed in log space; a batch where it would overflow the
    feature dtype raises an ``OverflowError`` instead of producing inf. The draws ``omega`` and
    ``b`` are buffers: saved in ``state_dict``, moved by ``.to(device)``, never trained.

    Args:
        system (ControlSystem): the system (its ``f``, ``r`` and ``obs``).
        num_features (int): the number ``m`` of random features.
        bandwidth (float, optional): the kernel bandwidth. Defaults to 1.0.
        alpha (float, optional): the factorisation scale in ``[0, 1)``. Defaults to 0.0.
        coordinate_scale (sequence of float, optional): per-coordinate bandwidth multipliers
            (see :class:`SpectralFeatures`). Defaults to ``None``.
        seed (int, optional): seed of the draws; from the global torch generator if ``None``.
        dtype (torch.dtype, optional): dtype of the buffers and features. Defaults to float32.
        in_keys, out_keys, append_reward: see :class:`SpectralFeatures`.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_env
        >>> from sdec_trl.transforms import RandomFourierFeatures
        >>> from torchrl.envs import TransformedEnv
        >>> base = make_env("pendulum", num_envs=4, sigma=1.0, seed=0)
        >>> features = RandomFourierFeatures(base.system, num_features=256, seed=0)
        >>> env = TransformedEnv(base, features)
        >>> rollout = env.rollout(10)
        >>> rollout["next", "features"].shape  # [psi(f(s, a)), r(s, a)] of the action taken
        torch.Size([4, 10, 257])
        >>> torch.allclose(rollout["next", "features"][..., -1:], rollout["next", "reward"])
        True
    """

    def __init__(
        self,
        system: ControlSystem,
        num_features: int,
        *,
        bandwidth: float = 1.0,
        alpha: float = 0.0,
        coordinate_scale=None,
        seed: int | None = None,
        dtype: torch.dtype = torch.float32,
        in_keys=None,
        out_keys=None,
        append_reward: bool = True,
    ) -> None:
        super().__init__(
            system,
            num_features,
            bandwidth=bandwidth,
            alpha=alpha,
            coordinate_scale=coordinate_scale,
            seed=seed,
            in_keys=in_keys,
            out_keys=out_keys,
            append_reward=append_reward,
        )
        gen = self._generator()
        omega = torch.randn(self.obs_dim, num_features, generator=gen, dtype=torch.float64)
        phase = torch.rand(num_features, generator=gen, dtype=torch.float64) * (2 * math.pi)
        if self.coordinate_scale is not None:  # omega_k ~ N(0, (bandwidth c_k)^-2)
            omega = omega / self.coordinate_scale[:, None]
        self.register_buffer("omega", (omega / self.bandwidth).to(dtype))
        self.register_buffer("phase", phase.to(dtype))

    def feature_map(self, z: torch.Tensor) -> torch.Tensor:
        """``psi_rf(z)`` of eq. ``alg_phi_rf_defn``: ``[*B, obs_dim] -> [*B, m]``."""
        if z.shape[-1] != self.obs_dim:
            raise ValueError(
                f"z must have width obs_dim = {self.obs_dim}, got shape {tuple(z.shape)}."
            )
        omega, phase = self.omega, self.phase
        if z.dtype != omega.dtype:
            z = z.to(omega.dtype)
        if self.alpha != 0.0:
            omega = omega * (1.0 / math.sqrt(1.0 - self.alpha**2))
        arg = fourier_argument(z, omega, phase)
        if torch.compiler.is_compiling():
            return self._scaled(arg.sin(), z)
        return self._scaled(arg.sin() if needs_graph(z) else arg.sin_(), z)

    def _scaled(self, psi: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``psi`` times the Bochner scale ``g_alpha(z) / alpha^d`` (none for ``alpha = 0``)."""
        if self.alpha == 0.0:
            return psi
        return psi * feature_scale(self.standardize(z), self.alpha, self.bandwidth).unsqueeze(-1)
