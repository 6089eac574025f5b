"""Nystrom features: the Mercer truncation ``psi_nys`` (Algorithm 2, eq. ``alg_phi_nystrom_defn``)."""

from __future__ import annotations

import warnings

import torch

from sdec_trl.checks import check_real
from sdec_trl.systems import ControlSystem
from sdec_trl.transforms.kernels import (
    EIGENSOLVERS,
    feature_scale,
    k_alpha,
    sample_p_alpha,
    top_eigenpairs,
)
from sdec_trl.transforms.spectral import SpectralFeatures

__all__ = ["NystromFeatures"]

_LANDMARK_DISTRIBUTIONS = ("box", "p_alpha")


class NystromFeatures(SpectralFeatures):
    r"""Nystrom spectral dynamics embedding ``phi_nys(s, a) = [psi_nys(s, a), r(s, a)]``.

    The finite truncation of Lemma "Mercer linear representation" (paper, Algorithm 2, eq.
    ``alg_phi_nystrom_defn``, derived in the appendix "Derivation of Nystrom method"): draw
    landmarks ``x_1..x_n`` from ``mu_nys``, form the Gram matrix ``K_{jl} = k_alpha(x_j, x_l)``,
    take its top ``m`` eigenpairs ``K u_i = lambda_i u_i`` (float64), and with ``z = obs(f(s, a))``

    .. math::

        \psi_i(s, a) = \frac{g_\alpha(z)}{\alpha^d \sqrt{\lambda_i}}
            \sum_{l=1}^{n} U_{l,i}\, k_\alpha\Big(x_l, \frac{z}{1 - \alpha^2}\Big).

    :meth:`kernel_features` is the inner map ``varphi(x) = Lambda^{-1/2} U^T k_alpha(X, x)``,
    whose inner products are the rank-``m`` Nystrom approximation of ``k_alpha`` (exact on the
    landmarks when ``m = n``).

    Numerics: the Gram matrix and its eigendecomposition are float64 (``eigensolver`` picks an
    exact or a randomized block Krylov solver whose Ritz residuals are checked against
    ``lambda_m``, see
    :func:`~sdec_trl.transforms.kernels.top_eigenpairs`);
    eigenvalues below ``eigenvalue_floor * lambda_1`` are floored (with a warning: those
    features are numerically degenerate, the paper's Assumption 3); the scale
    ``g_alpha / alpha^d`` is computed in log space and raises ``OverflowError`` rather than inf.

    Args:
        system (ControlSystem): the system (its ``f``, ``r`` and ``obs``).
        num_features (int): the number ``m`` of features, at most ``num_landmarks``.
        num_landmarks (int, optional): the number ``n`` of landmarks to draw (not needed when
            ``landmarks`` is given).
        bandwidth (float, optional): the kernel bandwidth. Defaults to 1.0.
        alpha (float, optional): the factorisation scale in ``[0, 1)``. Defaults to 0.0.
        coordinate_scale (sequence of float, optional): per-coordinate bandwidth multipliers
            (see :class:`SpectralFeatures`); landmarks stay in observation coordinates.
            Defaults to ``None``.
        landmarks (Tensor, optional): ``[n, obs_dim]`` landmarks given by the user (e.g.
            observations from a replay buffer); overrides the distribution.
        landmark_distribution (str, optional): ``"box"`` (uniform in ``box``, the authors'
            choice) or ``"p_alpha"`` (the paper's analysis, ``N(0, (bw / alpha)^2 I)``, for
            ``alpha > 0``). Defaults to ``"box"``.
        box (tuple of sequences, optional): ``(low, high)`` of the uniform box; defaults to
            the system's ``observation_low`` / ``observation_high``.
        seed (int, optional): seed of the landmark draws and of the randomized solver.
        eigensolver (str, optional): ``"auto"``, ``"exact"``, ``"krylov"`` or ``"randomized"``
            (:func:`~sdec_trl.transforms.kernels.top_eigenpairs`).
        eigenvalue_floor (float, optional): relative floor of the eigenvalues; defaults to
            ``1e-7`` for float32 features and ``1e-12`` for float64.
        dtype (torch.dtype, optional): dtype of the feature buffers. Defaults to float32.
        in_keys, out_keys, append_reward: see :class:`SpectralFeatures`.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.transforms import NystromFeatures
        >>> system = make_system("pendulum", sigma=1.0)
        >>> features = NystromFeatures(system, num_features=64, num_landmarks=256, seed=0)
        >>> s = system.sample_initial_state(8, torch.Generator().manual_seed(0))
        >>> features.phi(s, torch.zeros(8, 1)).shape
        torch.Size([8, 65])
        >>> x = features.landmarks[:3].double()
        >>> exact = NystromFeatures(system, 256, landmarks=features.landmarks, dtype=torch.float64)
        >>> k_hat = exact.kernel_features(x) @ exact.kernel_features(x).T  # m = n: exact
        >>> bool(torch.allclose(k_hat, exact.gram(x, x), atol=1e-8))
        True
    """

    def __init__(
        self,
        system: ControlSystem,
        num_features: int,
        *,
        num_landmarks: int | None = None,
        bandwidth: float = 1.0,
        alpha: float = 0.0,
        coordinate_scale=None,
        landmarks: torch.Tensor | None = None,
        landmark_distribution: str = "box",
        box=None,
        seed: int | None = None,
        eigensolver: str = "auto",
        eigenvalue_floor: float | None = None,
        dtype: torch.dtype = torch.float32,
        in_keys=None,
        out_keys=None,
        append_reward: bool = True,
    ) -> None:
        if eigensolver not in EIGENSOLVERS:
            raise ValueError(f"eigensolver must be one of {EIGENSOLVERS}, got {eigensolver!r}.")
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
        x, self._sampling_box = self._landmarks(
            num_landmarks, landmarks, landmark_distribution, box, gen
        )
        n = x.shape[0]
        if num_features > n:
            raise ValueError(
                f"num_features ({num_features}) must not exceed num_landmarks ({n}): the Gram "
                "matrix has only num_landmarks eigenpairs."
            )
        if eigenvalue_floor is None:
            eigenvalue_floor = 1e-7 if dtype == torch.float32 else 1e-12
        check_real("eigenvalue_floor", eigenvalue_floor, low=0.0, high=1.0, high_open=True)
        self.num_landmarks = n
        self.landmark_distribution = "given" if landmarks is not None else landmark_distribution
        self.eigensolver = eigensolver
        self.eigenvalue_floor = float(eigenvalue_floor)
        x, eigvals, projection = self._build(x, gen)
        self.register_buffer("landmarks", x.to(dtype))
        self.register_buffer("eigenvalues", eigvals)
        self.register_buffer("projection", projection.to(dtype))

    def _build(self, x: torch.Tensor, gen: torch.Generator, stacklevel: int = 3):
        """``(landmarks, eigenvalues, projection)`` of landmarks ``x`` (float64): the top
        ``m`` eigenpairs of their Gram matrix, floored (with a warning), and
        ``U Lambda^{-1/2}``."""
        gram = self.gram(x, x)
        eigvals, eigvecs = top_eigenpairs(
            gram, self.num_features, method=self.eigensolver, floor=self.eigenvalue_floor,
            generator=gen,
        )  # fmt: skip
        floor = self.eigenvalue_floor * float(eigvals[0])
        self.num_floored = int((eigvals < floor).sum())
        if self.num_floored:
            warnings.warn(
                f"NystromFeatures: {self.num_floored} of the {self.num_features} leading "
                f"eigenvalues of the {x.shape[0]}x{x.shape[0]} Gram matrix are below "
                f"{self.eigenvalue_floor:g} * lambda_1 and were floored; those features are "
                "numerically degenerate (the paper's Assumption 3). Use fewer features, more "
                "landmarks, a larger box or a smaller bandwidth.",
                UserWarning,
                stacklevel=stacklevel,
            )
        eigvals = eigvals.clamp_min(max(floor, torch.finfo(torch.float64).tiny))
        return x, eigvals, eigvecs / eigvals.sqrt()

    @torch.no_grad()
    def set_landmarks(self, landmarks: torch.Tensor) -> None:
        """Rebuilds the features on new landmarks, in place: ``landmarks``, ``eigenvalues`` and
        ``projection`` are overwritten (same shapes, so every module holding them, and a
        compiled graph, sees the new ones), e.g. with points drawn from a replay buffer (the
        data's own distribution as ``mu_nys``; what
        :class:`~sdec_trl.training.SACTrainer` does with ``landmark_source="warmup"``).

        Args:
            landmarks (Tensor): ``[num_landmarks, obs_dim]`` kernel arguments (for
                ``alpha = 0`` the points ``z = obs(f(s, a))`` themselves), finite.

        Examples:
            >>> import torch
            >>> from sdec_trl import make_system
            >>> from sdec_trl.transforms import NystromFeatures
            >>> system = make_system("pendulum")
            >>> features = NystromFeatures(system, 16, num_landmarks=32, seed=0)
            >>> points = torch.randn(32, 3)
            >>> features.set_landmarks(points)
            >>> torch.equal(features.landmarks, points)
            True
            >>> rebuilt = NystromFeatures(system, 16, landmarks=points, seed=0)
            >>> torch.equal(features.projection, rebuilt.projection)
            True
        """
        x, _ = self._landmarks(None, landmarks, None, None, None)
        if x.shape[0] != self.num_landmarks:
            raise ValueError(
                f"landmarks must have shape (num_landmarks, obs_dim) = ({self.num_landmarks}, "
                f"{self.obs_dim}), got {tuple(x.shape)}."
            )
        # stacklevel 4: past _build, this method and torch.no_grad's wrapper, to the caller
        x, eigvals, projection = self._build(x, self._generator(), stacklevel=4)
        self.landmarks.copy_(x)
        self.eigenvalues.copy_(eigvals)
        self.projection.copy_(projection)
        self._sampling_box = None
        self.landmark_distribution = "given"

    def _landmarks(self, num_landmarks, landmarks, distribution, box, gen):
        """``(landmarks, (low, high))`` with the box they were drawn from, or ``None``."""
        d = self.obs_dim
        if landmarks is not None:
            x = torch.as_tensor(landmarks).detach().to("cpu", torch.float64)
            if x.dim() != 2 or x.shape[1] != d:
                raise ValueError(
                    f"landmarks must have shape (num_landmarks, obs_dim) = (n, {d}) for system "
                    f"{self.system.name!r}, got {tuple(x.shape)}."
                )
            if num_landmarks is not None and num_landmarks != x.shape[0]:
                raise ValueError(
                    f"num_landmarks ({num_landmarks}) disagrees with the {x.shape[0]} given landmarks."
                )
            if not bool(torch.isfinite(x).all()):
                raise ValueError("landmarks must be finite.")
            return x, None
        if (
            isinstance(num_landmarks, bool)
            or not isinstance(num_landmarks, int)
            or num_landmarks < 1
        ):
            raise ValueError(
                f"num_landmarks must be an integer >= 1 (or give landmarks), got {num_landmarks!r}."
            )
        if distribution == "p_alpha":
            if self.alpha == 0.0:
                raise ValueError(
                    "landmark_distribution='p_alpha' needs alpha in (0, 1): p_alpha has standard "
                    "deviation bandwidth / alpha."
                )
            x = sample_p_alpha(num_landmarks, d, self.alpha, self.bandwidth, gen)
            if self.coordinate_scale is not None:  # drawn in z / c, returned in z
                x = x * self.coordinate_scale
            return x, None
        if distribution != "box":
            raise ValueError(
                f"landmark_distribution must be one of {_LANDMARK_DISTRIBUTIONS}, got {distribution!r}."
            )
        if box is None:
            if self.system.observation_low is None:
                raise ValueError(
                    f"system {self.system.name!r} defines no observation box: pass box=(low, high) "
                    "or landmarks (for a trainer: the config's landmark_low and landmark_high, "
                    "--landmark-low ... --landmark-high ... on the command line, or "
                    "landmark_source='warmup', --landmark-source warmup, to draw them from the "
                    "warm-up frames)."
                )
            low, high = self.system.observation_low, self.system.observation_high
            what = f"system {self.system.name!r}'s observation box"
        else:
            low, high = (torch.as_tensor(v, dtype=torch.float64).reshape(-1) for v in box)
            if low.numel() != d or high.numel() != d or not bool((low < high).all()):
                raise ValueError(
                    f"box must be (low, high) with {d} entries each and low < high, got {box!r}."
                )
            what = "box"
        if not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError(
                f"{what} must have finite bounds to sample landmarks uniformly in it, got "
                f"low={low.tolist()}, high={high.tolist()}; pass a finite box=(low, high) or "
                "landmarks."
            )
        x = low + (high - low) * torch.rand(num_landmarks, d, generator=gen, dtype=torch.float64)
        return x, (low, high)

    def coverage_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The box the landmarks were drawn from (``"box"``), else their bounding box: outside
        it the kernel features decay to zero. (The drawn landmarks' own extremes fall short of
        the box's faces, where points such as ``cos(theta) = 1`` lie.)"""
        if self._sampling_box is not None:
            low, high = self._sampling_box
            return low.to(self.landmarks), high.to(self.landmarks)
        return self.landmarks.amin(0), self.landmarks.amax(0)

    def _point_diagnostics(self, z: torch.Tensor) -> dict[str, float]:
        """``kernel_captured``: the mean of ``|varphi(x)|^2 / k_alpha(x, x)`` over the points'
        kernel arguments ``x``, the share of the kernel the rank-``m`` truncation reproduces
        there: near 1 where the landmarks cover the points, near 0 far from all of them (their
        features are then nearly zero, whatever the box says)."""
        phi = self.kernel_features(self.kernel_argument(z)).to(torch.float64)
        return {"kernel_captured": float(phi.pow(2).sum(-1).mean())}  # k_alpha(x, x) = 1

    def kernel_argument(self, z: torch.Tensor) -> torch.Tensor:
        """The point ``x = z / (1 - alpha^2)`` at which ``psi_nys(z)`` evaluates the kernel
        features ``varphi`` (eq. ``alg_phi_nystrom_defn``; ``x = z`` for ``alpha = 0``): the
        coordinates the landmarks live in, so points ``z = obs(f(s, a))`` become landmarks as
        ``set_landmarks(kernel_argument(z))``.

        Examples:
            >>> import torch
            >>> from sdec_trl import make_system
            >>> from sdec_trl.transforms import NystromFeatures
            >>> system = make_system("pendulum")
            >>> features = NystromFeatures(system, 4, num_landmarks=8, alpha=0.5, seed=0)
            >>> features.kernel_argument(torch.full((1, 3), 0.75))
            tensor([[1., 1., 1.]])
        """
        return z if self.alpha == 0.0 else z * (1.0 / (1.0 - self.alpha**2))

    def gram(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The exact kernel ``k_alpha(x_i, y_j)`` this truncation approximates."""
        return k_alpha(self.standardize(x), self.standardize(y), self.alpha, self.bandwidth)

    def kernel_features(self, x: torch.Tensor) -> torch.Tensor:
        """``varphi(x) = Lambda^{-1/2} U^T k_alpha(X, x)``: ``varphi(x)^T varphi(y) ~ k_alpha(x, y)``."""
        if x.shape[-1] != self.obs_dim:
            raise ValueError(
                f"x must have width obs_dim = {self.obs_dim}, got shape {tuple(x.shape)}."
            )
        landmarks, projection = self.landmarks, self.projection
        if x.dtype != landmarks.dtype:
            x = x.to(landmarks.dtype)
        return self.gram(x, landmarks) @ projection

    def feature_map(self, z: torch.Tensor) -> torch.Tensor:
        """``psi_nys(z)`` of eq. ``alg_phi_nystrom_defn``: ``[*B, obs_dim] -> [*B, m]``."""
        psi = self.kernel_features(self.kernel_argument(z))
        if self.alpha == 0.0:
            return psi
        scale = feature_scale(self.standardize(z.to(psi.dtype)), self.alpha, self.bandwidth)
        return psi * scale.unsqueeze(-1)
