r"""The kernel maths of the spectral dynamics embedding, written once.

Notation of the paper (section "Spectral Dynamics Embedding"), with the noise scale ``sigma`` of
the lemmas written here as the kernel ``bandwidth``:

- the Gaussian transition ``P(s' | s, a) = N(s'; f(s, a), bandwidth^2 I)`` (eq. ``transition``);
- ``g_alpha(z) = exp(alpha^2 |z|^2 / (2 (1 - alpha^2) bandwidth^2))`` and the feature scale
  ``g_alpha(z) / alpha^d`` of Lemma "Bochner linear representation" (``d`` the width of ``z``);
  for ``alpha = 0`` the scale is 1, the plain random-feature decomposition of Ren et al. 2022;
- ``p_alpha(s') = alpha^d / (2 pi bandwidth^2)^{d/2} exp(-|alpha s'|^2 / (2 bandwidth^2))``, the
  Gaussian of standard deviation ``bandwidth / alpha`` the lemma factors out;
- ``k_alpha(x, x') = exp(-(1 - alpha^2) |x - x'|^2 / (2 bandwidth^2))``, the kernel of Lemma
  "Mercer linear representation" and of the Nystrom features.

Every feature class and every test calls these functions; nothing else re-derives them.
"""

from __future__ import annotations

import math
import warnings

import torch

from sdec_trl.checks import check_int, check_positive, check_positive_sequence, check_real

Tensor = torch.Tensor

__all__ = [
    "EIGENSOLVERS",
    "check_alpha",
    "check_bandwidth",
    "check_coordinate_scale",
    "feature_scale",
    "gaussian_kernel",
    "k_alpha",
    "log_feature_scale",
    "log_p_alpha",
    "needs_graph",
    "sample_p_alpha",
    "squared_distances",
    "top_eigenpairs",
    "underflow_cutoff",
]


def check_alpha(alpha) -> float:
    """Validates the factorisation scale ``alpha`` in ``[0, 1)``."""
    return check_real("alpha", alpha, low=0.0, high=1.0, high_open=True)


def check_bandwidth(bandwidth) -> float:
    """Validates the kernel bandwidth (a positive finite number)."""
    return check_positive("bandwidth", bandwidth)


def check_coordinate_scale(scale, dim: int) -> Tensor | None:
    """Validates per-coordinate bandwidth multipliers: ``None`` or ``dim`` positive finite numbers
    (a sequence, or a tensor / array of any shape with ``dim`` entries); float64."""
    if scale is None:
        return None
    values = scale
    if not isinstance(scale, (list, tuple)):
        try:
            values = torch.as_tensor(scale, dtype=torch.float64).reshape(-1).tolist()
        except (TypeError, ValueError, RuntimeError):
            pass  # refused below, with the value as given
    values = check_positive_sequence(
        "coordinate_scale", values, dim, what=" (one per coordinate of obs(f(s, a)))"
    )
    return torch.tensor(values, dtype=torch.float64)


def needs_graph(*tensors: Tensor) -> bool:
    """Whether autograd records an operation on ``tensors`` (else in-place updates are safe)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def squared_distances(x: Tensor, y: Tensor) -> Tensor:
    """Pairwise squared Euclidean distances ``|x_i - y_j|^2``, shape ``[*B, n, m]``.

    Uses ``|x|^2 + |y|^2 - 2 x.y`` (one matrix product), clamped at zero; differentiable
    everywhere, unlike ``torch.cdist`` at coincident points. Without autograd the large
    ``[n, m]`` matrix is updated in place (a Gram matrix of 8192 landmarks is 512 MB).
    """
    xx = (x * x).sum(-1, keepdim=True)
    yy = (y * y).sum(-1, keepdim=True)
    # [x, |x|^2, 1] . [-2 y, 1, |y|^2] = |x - y|^2 in one product: the [*B, n, m] result is
    # then only read contiguously (a compiled kernel that also read the d-strided rows of y
    # for |y|^2 ran scalar, not vectorised: 2.5 ms of a 12 ms SAC update, Nystrom m = 512)
    xa = torch.cat([x, xx, torch.ones_like(xx)], -1)
    ya = torch.cat([-2.0 * y, torch.ones_like(yy), yy], -1)
    prod = xa @ ya.transpose(-1, -2)
    if needs_graph(x, y):
        return prod.clamp_min(0.0)
    return prod.clamp_min_(0.0)


def underflow_cutoff(dtype: torch.dtype) -> float:
    """The exponent below which :func:`gaussian_kernel` returns exactly 0: ``log(tiny) / 2``.

    ``exp(-u)`` for ``u`` past ``-log(tiny)`` (87 in float32) is a subnormal number, and
    subnormal operands slow a CPU's matrix product by an order of magnitude: with the
    drone's Nystrom features (1024 x 512 kernel values against 512 landmarks, 5.5 % of them
    subnormal) the projection took 41 ms instead of 3.5 ms (benchmarks/nystrom_speed.py). Values
    below ``sqrt(tiny)`` (1e-19 in float32, 1e-154 in float64) are set to 0, so that neither
    they nor their products with the projection are subnormal; the error is below
    ``sqrt(tiny)`` per entry, far under float32 rounding of any kernel value that matters.
    """
    return 0.5 * math.log(torch.finfo(dtype).tiny)


def gaussian_kernel(x: Tensor, y: Tensor, bandwidth: float) -> Tensor:
    """Gaussian kernel matrix ``exp(-|x_i - y_j|^2 / (2 bandwidth^2))``.

    Entries below ``sqrt(tiny)`` of the dtype are exactly 0 (:func:`underflow_cutoff`: no
    subnormal numbers, which would slow every product with the matrix); their gradient is 0.
    """
    sq = squared_distances(x, y)
    cutoff = underflow_cutoff(sq.dtype)
    if needs_graph(x, y):
        u = sq * (-0.5 / bandwidth**2)
        return torch.where(u < cutoff, 0.0, torch.exp(u))
    u = sq.mul_(-0.5 / bandwidth**2)
    return u.masked_fill_(u < cutoff, -math.inf).exp_()


def k_alpha(x: Tensor, y: Tensor, alpha: float, bandwidth: float) -> Tensor:
    """The Mercer kernel ``k_alpha(x, y) = exp(-(1 - alpha^2) |x - y|^2 / (2 bandwidth^2))``."""
    return gaussian_kernel(x, y, bandwidth / math.sqrt(1.0 - alpha**2))


def log_feature_scale(z: Tensor, alpha: float, bandwidth: float) -> Tensor:
    """``log(g_alpha(z) / alpha^d)``, shape ``[*B]`` (zero for ``alpha = 0``)."""
    if alpha == 0.0:
        return z.new_zeros(z.shape[:-1])
    d = z.shape[-1]
    sq = (z * z).sum(-1)
    return sq * (alpha**2 / (2.0 * (1.0 - alpha**2) * bandwidth**2)) - d * math.log(alpha)


def feature_scale(z: Tensor, alpha: float, bandwidth: float) -> Tensor | None:
    """``g_alpha(z) / alpha^d`` computed in log space; ``None`` for ``alpha = 0`` (scale 1).

    Raises:
        OverflowError: when the scale is not representable in ``z``'s dtype (it grows like
            ``exp(alpha^2 |z|^2 / (2 (1 - alpha^2) bandwidth^2))``), instead of returning inf.
    """
    if alpha == 0.0:
        return None
    log_scale = log_feature_scale(z, alpha, bandwidth)
    limit = math.log(torch.finfo(z.dtype).max) - 1.0  # head-room for the cosine/kernel factor
    worst = log_scale.max() if log_scale.numel() else log_scale.new_zeros(())
    if bool(worst > limit) or not bool(torch.isfinite(worst)):
        norm = float(z.detach().norm(dim=-1).max())
        raise OverflowError(
            f"the feature scale g_alpha(z) / alpha^d = exp({float(worst):.1f}) overflows "
            f"{z.dtype} (|z| up to {norm:.3g}, alpha = {alpha}, bandwidth = {bandwidth}); "
            f"use a smaller alpha, a larger bandwidth, or float64."
        )
    return torch.exp(log_scale)


def log_p_alpha(s: Tensor, alpha: float, bandwidth: float) -> Tensor:
    """``log p_alpha(s)``: ``N(0, (bandwidth / alpha)^2 I)`` as written in the Bochner lemma."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"p_alpha is defined for alpha in (0, 1), got {alpha!r}.")
    d = s.shape[-1]
    return (
        d * math.log(alpha)
        - 0.5 * d * math.log(2.0 * math.pi * bandwidth**2)
        - (alpha**2) * (s * s).sum(-1) / (2.0 * bandwidth**2)
    )


def sample_p_alpha(
    n: int, d: int, alpha: float, bandwidth: float, generator: torch.Generator, dtype=torch.float64
) -> Tensor:
    """``n`` draws from ``p_alpha`` in ``R^d`` (standard deviation ``bandwidth / alpha``)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"p_alpha is defined for alpha in (0, 1), got {alpha!r}.")
    return torch.randn(n, d, generator=generator, dtype=dtype) * (bandwidth / alpha)


#: the methods of :func:`top_eigenpairs`
EIGENSOLVERS = ("auto", "exact", "krylov", "randomized")


def _exact_eigenpairs(matrix: Tensor, k: int) -> tuple[Tensor, Tensor]:
    vals, vecs = torch.linalg.eigh(matrix)
    return vals.flip(-1)[:k], vecs.flip(-1)[:, :k]


def _small_eigenpairs(small: Tensor, k: int, floor: float) -> tuple[Tensor, Tensor, Tensor]:
    """The top ``k`` eigenpairs of the (symmetrised) projected matrix ``Q^T A Q`` and the
    residual test's scale ``max(lambda_k, floor lambda_1)``."""
    vals, vecs = torch.linalg.eigh(0.5 * (small + small.transpose(-1, -2)))
    vals, vecs = vals.flip(-1)[:k], vecs.flip(-1)[:, :k]
    scale = torch.maximum(vals[-1], floor * vals[0]).clamp_min(torch.finfo(vals.dtype).tiny)
    return vals, vecs, scale


def _residual_ratio(image: Tensor, ritz: Tensor, vecs: Tensor, vals: Tensor, scale) -> float:
    """The largest Ritz residual ``|A u_i - lambda_i u_i|`` over ``scale``, with ``image = A Q``
    and ``ritz = Q vecs``."""
    return float((image @ vecs - ritz * vals).norm(dim=0).max() / scale)


def _ritz_check(basis: Tensor, image: Tensor, k: int, floor: float, residual: bool = True):
    """Rayleigh-Ritz on an orthonormal ``basis`` with ``image = A basis``: the top ``k`` Ritz
    pairs and their largest residual ``|A u_i - lambda_i u_i|`` over ``max(lambda_k, floor
    lambda_1)`` (``None`` with ``residual=False``)."""
    vals, vecs, scale = _small_eigenpairs(basis.transpose(-1, -2) @ image, k, floor)
    ritz = basis @ vecs
    if not residual:
        return vals, ritz, None
    return vals, ritz, _residual_ratio(image, ritz, vecs, vals, scale)


def _orthonormal_complement(projected: Tensor, basis: Tensor) -> Tensor:
    """An orthonormal basis of the columns of ``projected`` (a block with ``basis``'s span
    already projected out once), with that span projected out again after a QR, and a second
    QR (so columns that were numerically in the span, where the Krylov space is exhausted,
    still come out orthogonal to it)."""
    block = torch.linalg.qr(projected).Q
    block = block - basis @ (basis.transpose(-1, -2) @ block)
    return torch.linalg.qr(block).Q


def _times(matrix: Tensor, block: Tensor) -> Tensor:
    """``matrix @ block`` for a tall, narrow ``block``, computed as ``(block^T matrix^T)^T``:
    the same product, which MKL on two cores runs at the speed of a wide product in this
    orientation (``[8192, 8192] x [8192, 96]`` float64: 84 GFLOP/s against 71, with 128
    columns 83 against 50; benchmarks/RESULTS.md, issue 15 item 3)."""
    rows = block.transpose(-1, -2).contiguous()
    return (rows @ matrix.transpose(-1, -2)).transpose(-1, -2)


def _block_krylov(matrix, k, block_size, max_width, tol, floor, generator, history=None):
    """Checked block Lanczos with full re-orthogonalisation, started from ``A Omega``
    (``block_size <= max_width <= n``, ``k <= max_width``).

    Returns ``(eigenvalues, eigenvectors, ratio, width)``: the top ``k`` Ritz pairs of the
    Krylov space ``span(A Omega, A^2 Omega, ...)`` at the first width whose largest residual
    ratio is within ``tol`` (or the last width tried, with ``ratio > tol``).

    The checks before the last are cheap: with ``Q = [Q_0, ..., Q_j]`` orthonormal and each
    ``A Q_i`` (``i < j``) inside the span of ``Q_0, ..., Q_{i+1}`` (that is how the blocks are
    made), a Ritz pair ``(theta, Q y)`` of ``T = Q^T A Q`` has the residual ``A Q y - theta Q y
    = (I - Q Q^T) A Q_j y_j``, with ``y_j`` the last block's rows of ``y`` (the block Lanczos
    relation): the projection ``(I - Q Q^T) A Q_j`` is the next block's first step anyway, so
    a check costs one ``[n, b] x [b, k]`` product and the small eigenproblem, and ``T`` grows
    by the projection's coefficients ``Q^T A Q_j``. Where that estimate passes (or the space
    is as wide as allowed), the residuals are computed in full from the stored products, and
    that full figure is the one returned. ``history``, a list, gets ``(width, estimate)`` of
    every check."""
    n = matrix.shape[-1]
    sketch = torch.randn(
        n, block_size, generator=generator, dtype=matrix.dtype, device=matrix.device
    )
    # Q = [Q_0, ..., Q_j] and A Q, written block by block into buffers of max_width columns
    basis_all, images_all = matrix.new_empty(n, max_width), matrix.new_empty(n, max_width)
    basis_all[:, :block_size] = torch.linalg.qr(_times(matrix, sketch)).Q
    small = matrix.new_zeros(max_width, max_width)  # T = Q^T A Q, grown block by block
    width = last = block_size
    previous = math.inf
    while True:
        basis, images = basis_all[:, :width], images_all[:, :width]
        block = slice(width - last, width)
        images[:, block] = _times(matrix, basis[:, block])  # A Q_j: the check's and the next's
        coefficients = basis.transpose(-1, -2) @ images[:, block]  # Q^T A Q_j
        small[:width, block] = coefficients
        small[block, :width] = coefficients.transpose(-1, -2)
        outside = images[:, block] - basis @ coefficients  # (I - Q Q^T) A Q_j: the next start
        step = min(block_size, max_width - width)
        if width >= k + block_size // 2 or step <= 0:
            vals, vecs, scale = _small_eigenpairs(small[:width, :width], k, floor)
            ratio = float((outside @ vecs[block]).norm(dim=0).max() / scale)
            if history is not None:
                history.append((width, ratio))
            if ratio <= tol or step <= 0:
                ritz = basis @ vecs
                ratio = _residual_ratio(images, ritz, vecs, vals, scale)
                if ratio <= tol or step <= 0:
                    return vals, ritz, ratio, width
            rate = ratio / previous
            left = -(-(max_width - width) // block_size)
            if rate >= 1.0 or ratio * rate**left > tol:
                return vals, basis @ vecs, ratio, width  # the contraction cannot reach tol
            previous = ratio
        basis_all[:, width : width + step] = _orthonormal_complement(outside[:, :step], basis)
        width, last = width + step, step


def top_eigenpairs(
    matrix: Tensor,
    k: int,
    *,
    method: str = "auto",
    oversample: int | None = None,
    power_iterations: int | None = None,
    tol: float = 0.01,
    floor: float = 0.0,
    max_power_iterations: int = 4,
    block_size: int | None = None,
    max_width: int | None = None,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """The ``k`` largest eigenpairs of a symmetric PSD matrix, in decreasing order.

    ``"exact"`` is ``torch.linalg.eigh`` (``O(n^3)``: about 1.5 s at ``n = 2048`` on two cores,
    minutes at ``n = 8192``). The two iterative solvers stop as soon as the Ritz pairs are
    accurate against the truncation they serve: the residuals ``|A u_i - lambda_i u_i|`` of
    the ``k`` Ritz pairs are computed from products the iteration has anyway, and it ends when
    the largest is at most ``tol * lambda_k``. ``lambda_{k+1} <= lambda_k`` is the spectral
    error of the rank-``k`` truncation itself, so the solver adds a ``tol`` fraction of it, and
    every Ritz value lies within ``tol * lambda_k`` of an eigenvalue; a caller that clamps the
    eigenvalues below ``floor * lambda_1`` gives ``floor``, and ``lambda_k`` counts as at least
    that much.

    - ``"krylov"`` (what ``"auto"`` picks for large matrices): block Lanczos with full
      re-orthogonalisation from a Gaussian block ``A Omega`` of ``block_size`` columns (a
      randomized block Krylov method, Musco and Musco 2015): each step costs one product
      ``[n, n] x [n, block_size]`` and widens the space by ``block_size`` columns, and the
      Ritz pairs of the whole space ``span(A Omega, ..., A^q Omega)`` are checked from the
      products already made once the width reaches ``k + block_size / 2`` (by the block
      Lanczos relation each check costs the small eigenproblem and one ``[n, block_size] x
      [block_size, k]`` product; the residuals are computed in full once that passes). At
      equal work it converges much faster than subspace iteration, which keeps only the last
      power: on the pendulum's 8,192-landmark box (``m = 512``) it passes the test at width
      768, about two products of ``[n, n] x [n, 768]`` where subspace iteration needs three
      and more (benchmarks/RESULTS.md, issue 15 item 3).
    - ``"randomized"``: randomized subspace iteration (Halko, Martinsson and Tropp 2011,
      Alg. 4.4 + 5.3), ``O(n^2 (k + p))`` per pass, checked after each pass; with an integer
      ``power_iterations`` it runs that many passes, unchecked.

    Where the spectrum decays too slowly for the test (a 7-D box) the iteration stops (at
    ``max_width`` columns, ``max_power_iterations`` passes, or as soon as the residuals'
    observed contraction cannot reach the bound in what is left); then ``"auto"`` falls back to
    the exact solver, while ``"krylov"`` and ``"randomized"`` return what they have, with a
    warning. ``"auto"`` picks ``"exact"`` for ``n <= 2048`` or when ``k + p`` exceeds
    ``n / 2``, else ``"krylov"``.

    Args:
        matrix: ``[n, n]`` symmetric positive semi-definite (float64 recommended).
        k: number of eigenpairs, ``1 <= k <= n``.
        method: ``"auto"``, ``"exact"``, ``"krylov"`` or ``"randomized"``.
        oversample: extra columns of the subspace iteration's sketch, and what ``"auto"``
            allows beyond ``k`` (default ``max(32, k // 2)``).
        power_iterations: fixed number of subspace-iteration passes, or ``None`` for the
            residual test (randomized only).
        tol: the residual test's bound, relative to ``lambda_k`` (iterative solvers).
        floor: ``lambda_k`` counts as at least ``floor * lambda_1`` in the residual test
            (iterative solvers); 0 by default.
        max_power_iterations: passes the residual test may take (randomized only).
        block_size: columns added per Krylov step (default ``max(32, 3 k // 16)``, the fastest
            of those measured on two machines; krylov only).
        max_width: the widest Krylov space tried (default ``min(n, 3 k)``; krylov only).
        generator: the random generator of the sketch (iterative solvers).

    Returns:
        ``(eigenvalues [k], eigenvectors [n, k])``.

    Examples:
        >>> import torch
        >>> from sdec_trl.transforms.kernels import gaussian_kernel, top_eigenpairs
        >>> x = torch.rand(3000, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        >>> gram = gaussian_kernel(x, x, 1.0)
        >>> vals, vecs = top_eigenpairs(gram, 20, method="krylov")
        >>> exact = torch.linalg.eigvalsh(gram).flip(0)[:20]
        >>> bool(((vals - exact).abs() <= 1e-6 * exact[0]).all())
        True
    """
    n = matrix.shape[-1]
    if matrix.dim() != 2 or matrix.shape[0] != n:
        raise ValueError(f"matrix must be square, got shape {tuple(matrix.shape)}.")
    if not 1 <= k <= n:
        raise ValueError(f"k must lie in [1, {n}], got {k}.")
    if power_iterations is not None:
        check_int("power_iterations", power_iterations, 0)
    check_real("tol", tol, low=0.0, low_open=True)
    check_real("floor", floor, low=0.0, high=1.0, high_open=True)
    check_int("max_power_iterations", max_power_iterations, 0)
    if block_size is not None:
        check_int("block_size", block_size, 1)
    if max_width is not None:
        check_int("max_width", max_width, k)
    if method not in EIGENSOLVERS:
        raise ValueError(f"method must be one of {EIGENSOLVERS}, got {method!r}.")
    p = max(32, k // 2) if oversample is None else int(oversample)
    fallback = method == "auto"
    if method == "auto":
        method = "exact" if (n <= 2048 or 2 * (k + p) > n) else "krylov"
    if method == "exact":
        return _exact_eigenpairs(matrix, k)
    if method == "krylov":
        widest = min(n, 3 * k if max_width is None else max_width)
        block = min(widest, max(32, 3 * k // 16) if block_size is None else block_size)
        vals, ritz, ratio, width = _block_krylov(matrix, k, block, widest, tol, floor, generator)
        if ratio <= tol:
            return vals, ritz
        if fallback:
            return _exact_eigenpairs(matrix, k)
        warnings.warn(
            f"top_eigenpairs: the block Krylov solver did not converge at width {width} of "
            f"{widest} (largest Ritz residual {ratio:.3g} * lambda_k, tol {tol:g}): the "
            "spectrum decays slowly; use method='exact' (or 'auto') or a larger max_width.",
            UserWarning,
            stacklevel=2,
        )
        return vals, ritz
    width = min(n, k + p)
    sketch = torch.randn(n, width, generator=generator, dtype=matrix.dtype, device=matrix.device)
    basis = torch.linalg.qr(matrix @ sketch).Q
    passes = max_power_iterations if power_iterations is None else power_iterations
    previous = math.inf
    for done in range(passes + 1):
        image = matrix @ basis  # A Q: the Rayleigh-Ritz step's and the next pass's product
        if power_iterations is None or done == passes:
            vals, ritz, ratio = _ritz_check(basis, image, k, floor, power_iterations is None)
            if power_iterations is not None or ratio <= tol:
                return vals, ritz
            rate = ratio / previous
            if rate >= 1.0 or ratio * rate ** (passes - done) > tol:
                break  # the observed contraction cannot reach tol in the passes left
            previous = ratio
        if done < passes:
            basis = torch.linalg.qr(image).Q
    warnings.warn(
        f"top_eigenpairs: the randomized solver did not converge in {done} of {passes} passes "
        f"(largest Ritz residual {ratio:.3g} * lambda_k, tol {tol:g}): the spectrum decays "
        "slowly; use method='exact' (or 'auto'), more power_iterations or a larger oversample.",
        UserWarning,
        stacklevel=2,
    )
    return vals, ritz
