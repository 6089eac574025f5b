"""Spectral dynamics embeddings: the mathematics (kernel, Lemma 1, Nystrom) and the TorchRL plumbing."""

import math

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from sdec_trl import ControlSystem, make_env, make_system
from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures
from sdec_trl.transforms.kernels import (
    gaussian_kernel,
    k_alpha,
    log_p_alpha,
    top_eigenpairs,
    underflow_cutoff,
)

from .conftest import SYSTEM_NAMES, devices

PENDULUM = make_system("pendulum", sigma=1.0)


def plane_system(noise=0.5, box=1.0):
    """A 2-D system with identity observation and isotropic noise: P(s'|s,a) = N(f(s,a), noise^2 I)."""

    def f(s, a):
        return torch.stack(
            [s[..., 0] + 0.3 * torch.sin(s[..., 1]), 0.9 * s[..., 1] + 0.2 * a[..., 0]], -1
        )

    return ControlSystem(
        name="plane",
        state_dim=2,
        action_dim=1,
        dynamics=f,
        reward=lambda s, a: -(s**2).sum(-1) - 0.1 * a[..., 0] ** 2,
        sample_initial_state=lambda b, g: torch.rand(b, 2, generator=g, device=g.device) - 0.5,
        action_low=[-1.0],
        action_high=[1.0],
        noise_std=[noise, noise],
        horizon=20,
        dt=0.1,
        observation_low=[-box, -box],
        observation_high=[box, box],
    )


# ---------------------------------------------------------------------------- random features
def _rff_kernel_rms_error(m, bandwidth, pairs, seeds):
    x, y = pairs
    errs = []
    for seed in seeds:
        rff = RandomFourierFeatures(
            PENDULUM, m, bandwidth=bandwidth, seed=seed, dtype=torch.float64
        )
        approx = (2.0 / m) * (rff.feature_map(x) * rff.feature_map(y)).sum(-1)
        exact = torch.exp(-((x - y) ** 2).sum(-1) / (2 * bandwidth**2))
        errs.append(((approx - exact) ** 2).mean())
    return math.sqrt(float(torch.stack(errs).mean()))


def test_random_features_reproduce_gaussian_kernel_with_error_like_m_to_minus_half():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(400, 3, generator=gen, dtype=torch.float64)
    y = x + 0.8 * torch.randn(400, 3, generator=gen, dtype=torch.float64)
    e256 = _rff_kernel_rms_error(256, 1.3, (x, y), seeds=range(6))
    e4096 = _rff_kernel_rms_error(4096, 1.3, (x, y), seeds=range(6))
    # Monte-Carlo error: each term has variance <= 1, so RMS <= 1/sqrt(m) ... and ~ m^-1/2
    assert e4096 < 1.0 / math.sqrt(4096)
    assert 3.0 < e256 / e4096 < 5.3  # sqrt(4096 / 256) = 4


def test_alpha_zero_is_plain_cosine_features():
    rff = RandomFourierFeatures(PENDULUM, 64, bandwidth=0.7, alpha=0.0, seed=3)
    z = torch.randn(10, 3)
    torch.testing.assert_close(rff.feature_map(z), torch.cos(z @ rff.omega + rff.phase))
    # the draws follow omega ~ N(0, bw^-2 I), b ~ U[0, 2 pi]
    big = RandomFourierFeatures(PENDULUM, 20000, bandwidth=0.7, seed=0, dtype=torch.float64)
    assert big.omega.std().item() == pytest.approx(1 / 0.7, rel=0.02)
    assert 0.0 <= big.phase.min() and big.phase.max() <= 2 * math.pi
    assert big.phase.mean().item() == pytest.approx(math.pi, rel=0.02)


def test_alpha_features_scale_as_g_alpha_over_alpha_d():
    alpha, bw = 0.4, 1.5
    rff = RandomFourierFeatures(
        PENDULUM, 32, bandwidth=bw, alpha=alpha, seed=1, dtype=torch.float64
    )
    z = torch.randn(5, 3, dtype=torch.float64)
    g = torch.exp(alpha**2 * (z**2).sum(-1) / (2 * (1 - alpha**2) * bw**2))
    expected = (
        g[:, None] / alpha**3 * torch.cos(z @ rff.omega / math.sqrt(1 - alpha**2) + rff.phase)
    )
    torch.testing.assert_close(rff.feature_map(z), expected)


def _bochner_density_error(m, alpha, seeds, system, sa, s_next):
    s, a = sa
    bw = float(system.noise_std[0])
    mean = system.dynamics(s, a)
    exact = torch.exp(-((s_next[None] - mean[:, None]) ** 2).sum(-1) / (2 * bw**2)) / (
        2 * math.pi * bw**2
    )
    errs = []
    for seed in seeds:
        rff = RandomFourierFeatures(
            system, m, bandwidth=bw, alpha=alpha, seed=seed, dtype=torch.float64
        )
        psi, _ = rff.embed(s, a)  # [P, m]
        mu = torch.exp(log_p_alpha(s_next, alpha, bw))[:, None] * torch.cos(
            math.sqrt(1 - alpha**2) * s_next @ rff.omega + rff.phase
        )  # [Q, m]
        approx = (2.0 / m) * psi @ mu.T  # the factor 2 of averaging over b
        errs.append(((approx - exact) ** 2).mean())
    return math.sqrt(float(torch.stack(errs).mean())), float(exact.max())


@pytest.mark.parametrize("alpha", [0.3, 0.6])
def test_bochner_lemma_reproduces_the_gaussian_transition_density(alpha):
    system = plane_system(noise=0.5)
    gen = torch.Generator().manual_seed(0)
    s = torch.rand(6, 2, generator=gen, dtype=torch.float64) - 0.5
    a = torch.rand(6, 1, generator=gen, dtype=torch.float64) * 2 - 1
    s_next = torch.rand(40, 2, generator=gen, dtype=torch.float64) * 2.4 - 1.2
    e_small, peak = _bochner_density_error(1024, alpha, range(4), system, (s, a), s_next)
    e_large, _ = _bochner_density_error(16384, alpha, range(4), system, (s, a), s_next)
    assert e_large < 0.03 * peak  # P(s'|s,a) is recovered to a few percent of its peak
    assert 2.8 < e_small / e_large < 5.5  # and the error shrinks like m^-1/2 (ratio 4)


def test_large_z_with_alpha_raises_instead_of_inf():
    rff = RandomFourierFeatures(PENDULUM, 16, alpha=0.9, seed=0)
    z = torch.full((2, 3), 40.0)
    with pytest.raises(OverflowError, match=r"g_alpha\(z\) / alpha\^d .* overflows torch.float32"):
        rff.feature_map(z)
    nys = NystromFeatures(PENDULUM, 8, num_landmarks=32, alpha=0.9, seed=0)
    with pytest.raises(OverflowError, match="overflows"):
        nys.feature_map(z)
    out = rff.feature_map(torch.full((2, 3), 2.0))  # moderate |z|: finite
    assert torch.isfinite(out).all()


def test_gradients_flow_through_f_and_r_to_the_action_and_match_finite_differences():
    system = make_system("pendulum", sigma=1.0)
    s = torch.tensor([[0.3, 1.0], [2.5, -2.0], [-1.0, 0.5]], dtype=torch.float64)
    a0 = torch.tensor([[0.5], [-1.2], [0.1]], dtype=torch.float64, requires_grad=True)
    for feats in (
        RandomFourierFeatures(system, 16, seed=0, dtype=torch.float64),
        RandomFourierFeatures(system, 16, alpha=0.3, seed=0, dtype=torch.float64),
        NystromFeatures(system, 12, num_landmarks=64, alpha=0.2, seed=0, dtype=torch.float64),
    ):
        assert torch.autograd.gradcheck(lambda a, feats=feats: feats.phi(s, a), (a0,))
        grad = torch.autograd.grad(feats.phi(s, a0).sum(), a0)[0]
        assert grad.abs().min() > 0  # the action really moves the features


# alpha > 0 checks the graph break of the overflow check (dynamo and AOTAutograd, as aot_eager
# runs them); alpha = 0 checks inductor's code of the unrolled projection
@pytest.mark.parametrize(("alpha", "backend"), [(0.0, "inductor"), (0.3, "aot_eager")])
# (dynamo, resuming after the overflow check's graph break, reads a non-leaf's .grad)
@pytest.mark.filterwarnings("ignore:The .grad attribute of a Tensor that is not a leaf")
def test_compiled_feature_map_equals_eager_values_and_gradients(alpha, backend):
    """Under torch.compile the projection is unrolled (see feature_map): same numbers."""
    feats = RandomFourierFeatures(make_system("pendulum"), 64, alpha=alpha, seed=0)
    s = torch.randn(32, 2)
    a = torch.randn(32, 1, requires_grad=True)
    w = torch.randn(65)

    def f(s, a):
        return feats.phi(s, a) @ w

    compiled = torch.compile(f, backend=backend)  # (alpha > 0: the check breaks the graph)
    eager = f(s, a)
    got = compiled(s, a)
    torch.testing.assert_close(got, eager, rtol=1e-5, atol=1e-5)
    grad_eager = torch.autograd.grad(eager.sum(), a)[0]
    grad = torch.autograd.grad(compiled(s, a).sum(), a)[0]
    torch.testing.assert_close(grad, grad_eager, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("grad", [False, True])
def test_gaussian_kernel_has_no_subnormal_entries_and_is_exact_above_the_cutoff(dtype, grad):
    # distances from 0 to 30 bandwidths: exp(-d^2 / 2) spans 1 down to far below float64's
    # smallest normal number, so the plain exponential would return subnormals in both dtypes
    x = torch.zeros(1, 1, dtype=dtype, requires_grad=grad)
    y = torch.linspace(0.0, 40.0, 4001, dtype=torch.float64).unsqueeze(-1)
    k = gaussian_kernel(x, y.to(dtype), 1.0)[0]
    tiny = torch.finfo(dtype).tiny
    assert not ((k > 0) & (k < tiny)).any()  # no subnormal numbers
    exact = torch.exp(-0.5 * y[:, 0] ** 2)  # float64 reference
    above = exact >= math.exp(underflow_cutoff(dtype)) * 1.01
    assert above.sum() > 100 and (~above).sum() > 100
    rtol = 2e-5 if dtype == torch.float32 else 1e-12  # rounding of d^2 times d^2 / 2 <= 44 / 354
    torch.testing.assert_close(k[above].double(), exact[above], rtol=rtol, atol=0.0)
    assert (k[exact < math.exp(underflow_cutoff(dtype)) * 0.99] == 0).all()
    assert float(exact[k.detach() == 0].max()) <= math.sqrt(tiny)  # what was zeroed was tiny
    if grad:  # d k / d x = (y - x) k: finite everywhere, exact above the cutoff, 0 below
        (g,) = torch.autograd.grad(k.sum(), x)
        reference = (y[:, 0] * exact)[above | (exact < math.exp(underflow_cutoff(dtype)) * 0.99)]
        assert torch.isfinite(g).all()
        torch.testing.assert_close(g.double()[0, 0], reference.sum(), rtol=rtol, atol=0.0)


def test_nystrom_kernel_matrix_of_far_next_states_has_no_subnormal_entries():
    # next states of random actions on the drone, against its landmarks: without the cutoff
    # about 5 % of these kernel values are subnormal (benchmarks/nystrom_speed.py)
    system = make_system("quadrotor2d")
    nys = NystromFeatures(system, 256, num_landmarks=256, seed=0)
    gen = torch.Generator().manual_seed(0)
    low, high = nys.coverage_box()
    z = low + (high - low) * (2.0 * torch.rand(2048, low.numel(), generator=gen) - 0.5)
    plain = torch.exp(-0.5 * torch.cdist(nys.standardize(z), nys.standardize(nys.landmarks)) ** 2)
    tiny = torch.finfo(torch.float32).tiny
    assert ((plain > 0) & (plain < tiny)).float().mean() > 0.001  # the case is exercised
    k = nys.gram(z, nys.landmarks)
    assert not ((k > 0) & (k < tiny)).any()
    torch.testing.assert_close(k, plain, atol=2 * math.sqrt(tiny), rtol=1e-4)


# ---------------------------------------------------------------------------- Nystrom
def test_nystrom_coverage_box_is_the_box_the_landmarks_were_drawn_from():
    # the hover has cos(theta) = 1, on the observation box's face and beyond every drawn
    # landmark's cosine: it is inside the box the landmarks cover
    system = make_system("quadrotor2d")
    nys = NystromFeatures(system, 64, num_landmarks=64, seed=0)
    low, high = nys.coverage_box()
    torch.testing.assert_close(low.double(), system.observation_low.double())
    torch.testing.assert_close(high.double(), system.observation_high.double())
    assert float(nys.landmarks[:, 4].max()) < 1.0
    hover = system.target_state.expand(8, -1)
    action = system.target_action.expand(8, -1)
    assert nys.coverage(hover, action)["outside_box"] == 0.0
    given = NystromFeatures(system, 64, landmarks=nys.landmarks, seed=0)  # given: their extremes
    torch.testing.assert_close(given.coverage_box()[1], nys.landmarks.amax(0))


def test_nystrom_set_landmarks_rebuilds_in_place_as_a_construction_on_them_would():
    system = make_system("cartpole")
    nys = NystromFeatures(system, 24, num_landmarks=40, seed=3, dtype=torch.float64)
    buffers = (nys.landmarks, nys.eigenvalues, nys.projection)
    points = torch.randn(40, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    nys.set_landmarks(points)
    assert all(a is b for a, b in zip(buffers, (nys.landmarks, nys.eigenvalues, nys.projection)))
    built = NystromFeatures(system, 24, landmarks=points, seed=3, dtype=torch.float64)
    for name in ("landmarks", "eigenvalues", "projection"):
        torch.testing.assert_close(getattr(nys, name), getattr(built, name), rtol=0, atol=0)
    # and so the features themselves are the construction's
    z = points[:8]
    torch.testing.assert_close(nys.feature_map(z), built.feature_map(z), rtol=0, atol=0)
    assert nys.landmark_distribution == "given"
    torch.testing.assert_close(nys.coverage_box()[1], points.amax(0))
    with pytest.raises(ValueError, match=r"shape \(num_landmarks, obs_dim\) = \(40, 5\)"):
        nys.set_landmarks(points[:39])
    with pytest.raises(ValueError, match="landmarks must be finite"):
        nys.set_landmarks(torch.full((40, 5), float("nan")))


@pytest.mark.parametrize("alpha", [0.0, 0.4])
def test_nystrom_coverage_reports_the_share_of_the_kernel_its_features_reproduce(alpha):
    system = plane_system()  # landmarks in [-1, 1]^2
    nys = NystromFeatures(
        system, 120, num_landmarks=120, bandwidth=0.25, alpha=alpha, seed=0, dtype=torch.float64
    )
    gen = torch.Generator().manual_seed(1)
    action = torch.zeros(256, 1)
    near = 0.6 * (torch.rand(256, 2, generator=gen) - 0.5)  # f(s, a) well inside the box
    far = near + 4.0  # f(s, a) some 12 bandwidths beyond every landmark
    inside, outside = nys.coverage(near, action), nys.coverage(far, action)
    assert inside["kernel_captured"] > 0.95 and inside["outside_box"] == 0.0
    assert outside["kernel_captured"] < 1e-6 and outside["outside_box"] == 1.0
    # it is the mean |varphi(x)|^2, and k_alpha(x, x) = 1
    x = nys.next_point(near, action) / (1.0 - alpha**2)
    want = nys.kernel_features(x).pow(2).sum(-1).mean()
    assert inside["kernel_captured"] == pytest.approx(float(want), rel=1e-8)


@pytest.mark.parametrize("alpha", [0.0, 0.4])
def test_nystrom_with_m_equal_n_is_exact_on_the_landmarks(alpha):
    system = plane_system()
    # 120 landmarks in [-1, 1]^2 at bandwidth 0.25: the Gram matrix is well conditioned (> 1e-10)
    nys = NystromFeatures(
        system, 120, num_landmarks=120, bandwidth=0.25, alpha=alpha, seed=0, dtype=torch.float64
    )
    assert nys.num_floored == 0
    x = nys.landmarks
    phi = nys.kernel_features(x)
    torch.testing.assert_close(phi @ phi.T, k_alpha(x, x, alpha, 0.25), atol=1e-8, rtol=0)
    if alpha == 0.0:  # the feature map is the inner map itself
        torch.testing.assert_close(nys.feature_map(x), phi)


@pytest.mark.filterwarnings("ignore:NystromFeatures.*were floored:UserWarning")  # n = 256 at bw 0.5
def test_nystrom_error_off_the_landmarks_falls_as_n_grows():
    system = plane_system()
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(500, 2, generator=gen, dtype=torch.float64) * 2 - 1
    y = torch.rand(500, 2, generator=gen, dtype=torch.float64) * 2 - 1
    errs = []
    for n in (16, 64, 256):
        e = []
        for seed in range(3):
            nys = NystromFeatures(
                system, n, num_landmarks=n, bandwidth=0.5, seed=seed, dtype=torch.float64
            )
            approx = (nys.kernel_features(x) * nys.kernel_features(y)).sum(-1)
            e.append((approx - gaussian_kernel(x, y, 0.5).diagonal()).abs().mean())
        errs.append(float(torch.stack(e).mean()))
    assert errs[0] > 3 * errs[1] > 9 * errs[2]
    assert errs[2] < 1e-3


def test_nystrom_features_are_linearly_independent():
    nys = NystromFeatures(PENDULUM, 48, num_landmarks=512, seed=0, dtype=torch.float64)
    gen = torch.Generator().manual_seed(2)
    s = PENDULUM.sample_initial_state(4000, gen, dtype=torch.float64) * torch.tensor(
        [1.0, 4.0], dtype=torch.float64
    )
    a = torch.rand(4000, 1, generator=gen, dtype=torch.float64) * 4 - 2
    psi, _ = nys.embed(s, a)
    sv = torch.linalg.svdvals(psi / math.sqrt(len(psi)))
    assert torch.linalg.matrix_rank(psi.T @ psi / len(psi)).item() == 48
    assert sv.min() / sv.max() > 1e-6


@pytest.mark.parametrize("method", ["krylov", "randomized"])
def test_iterative_eigensolvers_match_exact(method):
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(1500, 3, generator=gen, dtype=torch.float64) * 4 - 2
    gram = gaussian_kernel(x, x, 1.0)
    vals, vecs = top_eigenpairs(gram, 100, method="exact")
    # the residual test: every Ritz residual within 1 % of lambda_k, so each Ritz value
    # within that of an eigenvalue; here lambda_100 / lambda_1 ~ 1e-3
    r_vals, r_vecs = top_eigenpairs(gram, 100, method=method, generator=gen)
    residual = (gram @ r_vecs - r_vecs * r_vals).norm(dim=0)
    assert residual.max() <= 0.01 * r_vals[-1]
    assert ((r_vals - vals).abs() / vals).max() < 1e-3
    torch.testing.assert_close(r_vals[:50], vals[:50], rtol=1e-6, atol=0)
    torch.testing.assert_close(r_vecs.T @ r_vecs, torch.eye(100, dtype=torch.float64))
    # both give Nystrom approximations of the same quality
    exact_err = (gram - (vecs * vals) @ vecs.T).norm()
    rand_err = (gram - (r_vecs * r_vals) @ r_vecs.T).norm()
    assert rand_err < 1.001 * exact_err
    if method == "randomized":
        # a fixed number of passes, unchecked: two passes resolve the leading half to 1e-7
        f_vals, _ = top_eigenpairs(gram, 100, method=method, power_iterations=2, generator=gen)
        torch.testing.assert_close(f_vals[:50], vals[:50], rtol=1e-7, atol=0)
    else:
        # a Krylov space no wider than k is not enough here: the test fails, with a warning
        with pytest.warns(UserWarning, match="did not converge at width 100 of 100"):
            top_eigenpairs(gram, 100, method=method, max_width=100, generator=gen)


def test_the_krylov_solver_stays_orthonormal_where_the_krylov_space_is_exhausted():
    # a rank-5 matrix: after the first block every new direction is rounding noise; the
    # twice-projected QR keeps the basis orthonormal, so the Ritz pairs stay exact
    y = torch.randn(3000, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    matrix = y @ y.T
    vals, vecs = top_eigenpairs(matrix, 40, method="krylov", floor=1e-7)
    exact = torch.linalg.eigvalsh(y.T @ y).flip(0)
    torch.testing.assert_close(vals[:5], exact, rtol=1e-10, atol=0)
    assert vals[5:].abs().max() <= 1e-10 * vals[0]
    torch.testing.assert_close(vecs.T @ vecs, torch.eye(40, dtype=torch.float64))


def test_the_krylov_checks_residual_estimate_is_the_full_residual():
    # the block Lanczos relation: the residual of a Ritz pair (theta, Q y) is (I - Q Q^T) A Q_j
    # y_j, so the cheap check of each width equals the residuals of the Ritz pairs there,
    # computed here in full from the pairs the solver returns when stopped at that width
    from sdec_trl.transforms.kernels import _block_krylov

    x = torch.rand(1500, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 4
    gram = gaussian_kernel(x - 2, x - 2, 1.0)
    k, block, tol, floor = 100, 25, 1e-3, 1e-7
    history = []
    *_, ratio, width = _block_krylov(
        gram, k, block, 300, tol, floor, torch.Generator().manual_seed(1), history
    )
    assert ratio <= tol and width == history[-1][0] and len(history) >= 3
    estimates = dict(history)
    assert max(estimates.values()) > 100 * tol  # the early checks fail
    for w in estimates:
        vals, vecs, _, at = _block_krylov(
            gram, k, block, w, tol, floor, torch.Generator().manual_seed(1)
        )
        scale = torch.maximum(vals[-1], floor * vals[0])
        direct = float((gram @ vecs - vecs * vals).norm(dim=0).max() / scale)
        assert abs(direct - estimates[at]) <= 1e-6 * direct


def test_the_iterative_solvers_find_the_leading_eigenvectors_of_a_diagonal_matrix():
    # any set of a diagonal matrix's columns spans an invariant subspace on which the residual
    # test passes exactly: a start from columns of the matrix would return wrong eigenpairs
    # (benchmarks/RESULTS.md, issue 15 item 3); the Gaussian sketch puts every eigenvector in
    # the start (fast decay: no fallback)
    n, k = 2100, 20
    spectrum = 0.7 ** torch.arange(n, dtype=torch.float64)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    matrix = torch.diag(spectrum[perm])
    for method in ("krylov", "randomized"):
        gen = torch.Generator().manual_seed(1)
        vals, vecs = top_eigenpairs(matrix, k, method=method, generator=gen)
        torch.testing.assert_close(vals, spectrum[:k], rtol=1e-6, atol=0)
        assert (matrix @ vecs - vecs * vals).norm(dim=0).max() <= 0.01 * vals[-1]


def test_a_slowly_decaying_spectrum_falls_back_to_the_exact_solver():
    # eigenvalues 1 / (1 + i / 50) (lambda_200 = lambda_1 / 5, as slow as on a 7-D landmark
    # box): the iterations gain little per pass or block, so the residual test fails; "auto"
    # then solves exactly, "krylov" and "randomized" warn
    n, k = 2100, 200
    spectrum = 1.0 / (1.0 + torch.arange(n, dtype=torch.float64) / 50.0)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    matrix = torch.diag(spectrum[perm])
    vals, vecs = top_eigenpairs(matrix, k, method="auto")
    torch.testing.assert_close(vals, spectrum[:k])
    torch.testing.assert_close((matrix @ vecs - vecs * vals).norm(dim=0).max().item(), 0.0)
    with pytest.warns(UserWarning, match=r"did not converge in \d of 4 passes"):
        top_eigenpairs(matrix, k, method="randomized")
    with pytest.warns(
        UserWarning, match=r"block Krylov solver did not converge at width \d+ of 600"
    ):
        top_eigenpairs(matrix, k, method="krylov")
    with pytest.raises(ValueError, match="block_size"):
        top_eigenpairs(matrix, k, method="krylov", block_size=0)
    with pytest.raises(ValueError, match="max_width"):
        top_eigenpairs(matrix, k, method="krylov", max_width=k - 1)
    with pytest.raises(ValueError, match="method must be one of"):
        top_eigenpairs(matrix, k, method="lanczos")
    with pytest.raises(ValueError, match="power_iterations"):
        top_eigenpairs(matrix, k, method="randomized", power_iterations=-1)
    with pytest.raises(ValueError, match="tol"):
        top_eigenpairs(matrix, k, tol=0.0)


def test_tiny_eigenvalues_are_floored_with_a_warning():
    system = plane_system(box=0.05)  # a tiny box: the Gram matrix is nearly rank one
    with pytest.warns(UserWarning, match=r"of the 40 leading eigenvalues .* were floored"):
        nys = NystromFeatures(system, 40, num_landmarks=40, bandwidth=1.0, seed=0)
    assert nys.num_floored > 0
    s = torch.rand(10, 2) * 0.05
    assert torch.isfinite(nys.phi(s, torch.zeros(10, 1))).all()


def test_p_alpha_landmarks():
    nys = NystromFeatures(
        plane_system(),
        16,
        num_landmarks=4000,
        alpha=0.5,
        bandwidth=0.3,
        landmark_distribution="p_alpha",
        seed=0,
        dtype=torch.float64,
    )
    assert nys.landmarks.std().item() == pytest.approx(0.3 / 0.5, rel=0.05)


# ---------------------------------------------------------------------------- TorchRL plumbing
@pytest.mark.parametrize("name", SYSTEM_NAMES)
@pytest.mark.parametrize("kind", ["rff", "nystrom"])
def test_transform_inside_transformed_env(name, kind):
    base = make_env(name, num_envs=3, sigma=1.0, seed=0)
    if kind == "rff":
        feats = RandomFourierFeatures(base.system, 32, seed=0)
    else:
        feats = NystromFeatures(base.system, 16, num_landmarks=64, seed=0)
    env = TransformedEnv(base, feats)
    check_env_specs(env)
    assert env.observation_spec["features"].shape == (3, 33 if kind == "rff" else 17)
    roll = env.rollout(8)
    expected = feats.phi(roll["state"], roll["action"])  # phi(s_t, a_t) of the action taken
    torch.testing.assert_close(roll["next", "features"], expected)
    torch.testing.assert_close(roll["next", "features"][..., -1:], roll["next", "reward"])


def test_transform_on_a_replay_buffer_sample():
    env = make_env("cartpole", num_envs=4, sigma=1.0, seed=0)
    data = env.rollout(25, break_when_any_done=False).reshape(-1)
    feats = RandomFourierFeatures(env.system, 64, seed=0, append_reward=False, out_keys=["psi"])
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(1000), batch_size=32, transform=feats.clone()
    )
    rb.extend(data)
    sample = rb.sample()
    assert sample["psi"].shape == (32, 64)
    torch.testing.assert_close(sample["psi"], feats.embed(sample["state"], sample["action"])[0])


def test_custom_keys():
    feats = RandomFourierFeatures(
        PENDULUM, 8, seed=0, in_keys=[("agent", "s"), "u"], out_keys=["phi"]
    )
    from tensordict import TensorDict

    td = TensorDict({("agent", "s"): torch.zeros(2, 2), "u": torch.ones(2, 1)}, batch_size=[2])
    assert feats(td)["phi"].shape == (2, 9)


def test_draws_are_buffers_state_dict_round_trips_and_seeds_reproduce():
    a = RandomFourierFeatures(PENDULUM, 32, seed=5)
    b = RandomFourierFeatures(PENDULUM, 32, seed=5)
    c = RandomFourierFeatures(PENDULUM, 32, seed=6)
    z = torch.randn(4, 3)
    torch.testing.assert_close(a.feature_map(z), b.feature_map(z))
    assert not torch.allclose(a.feature_map(z), c.feature_map(z))
    assert set(a.state_dict()) == {"omega", "phase"}
    assert not list(a.parameters())
    c.load_state_dict(a.state_dict())
    torch.testing.assert_close(a.feature_map(z), c.feature_map(z))
    n1 = NystromFeatures(PENDULUM, 8, num_landmarks=40, seed=1)
    n2 = NystromFeatures(PENDULUM, 8, num_landmarks=40, seed=2)
    n2.load_state_dict(n1.state_dict())
    torch.testing.assert_close(n1.feature_map(z), n2.feature_map(z))
    assert set(n1.state_dict()) == {"landmarks", "eigenvalues", "projection"}


@pytest.mark.parametrize("device", devices())
def test_moving_to_a_device_moves_the_draws(device):
    feats = NystromFeatures(PENDULUM, 8, num_landmarks=40, seed=1).to(device)
    rff = RandomFourierFeatures(PENDULUM, 8, seed=1).to(device)
    assert feats.projection.device.type == rff.omega.device.type == torch.device(device).type
    s = torch.zeros(3, 2, device=device)
    assert feats.phi(s, torch.zeros(3, 1, device=device)).device.type == torch.device(device).type


@pytest.mark.parametrize(
    "build,match",
    [
        (
            lambda: RandomFourierFeatures(PENDULUM, 8, alpha=1.0),
            r"alpha must lie in \[0, 1\), got 1.0",
        ),
        (lambda: RandomFourierFeatures(PENDULUM, 8, alpha=-0.1), r"alpha must lie in \[0, 1\)"),
        (
            lambda: NystromFeatures(PENDULUM, 8, num_landmarks=16, alpha=1.5),
            r"alpha must lie in \[0, 1\)",
        ),
        (
            lambda: RandomFourierFeatures(PENDULUM, 0),
            r"num_features must be an integer >= 1, got 0",
        ),
        (
            lambda: RandomFourierFeatures(PENDULUM, 8, bandwidth=0.0),
            r"bandwidth must be a finite number > 0",
        ),
        (
            lambda: NystromFeatures(PENDULUM, 8, num_landmarks=16, bandwidth=-1.0),
            r"bandwidth must be",
        ),
        (
            lambda: NystromFeatures(PENDULUM, 32, num_landmarks=16),
            r"num_features \(32\) must not exceed num_landmarks \(16\)",
        ),
        (
            lambda: NystromFeatures(PENDULUM, 4, landmarks=torch.zeros(10, 2)),
            r"landmarks must have shape \(num_landmarks, obs_dim\) = \(n, 3\).*got \(10, 2\)",
        ),
        (
            lambda: NystromFeatures(PENDULUM, 4, landmarks=torch.zeros(10, 3), num_landmarks=12),
            r"num_landmarks \(12\) disagrees",
        ),
        (lambda: NystromFeatures(PENDULUM, 4), r"num_landmarks must be an integer >= 1"),
        (
            lambda: NystromFeatures(PENDULUM, 4, num_landmarks=16, landmark_distribution="p_alpha"),
            r"needs alpha in \(0, 1\)",
        ),
        (
            lambda: NystromFeatures(PENDULUM, 4, num_landmarks=16, landmark_distribution="grid"),
            r"landmark_distribution must be one of",
        ),
        (
            lambda: NystromFeatures(PENDULUM, 4, num_landmarks=16, box=([0, 0], [1, 1])),
            r"box must be \(low, high\) with 3 entries",
        ),
        (
            lambda: NystromFeatures(PENDULUM, 4, num_landmarks=16, eigensolver="lanczos"),
            r"eigensolver must be one of \('auto', 'exact', 'krylov', 'randomized'\), got 'lanczos'",
        ),
        (lambda: RandomFourierFeatures("pendulum", 8), r"system must be a sdec_trl\.ControlSystem"),
    ],
)
def test_bad_input_raises_with_the_argument_named(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_features_of_another_system_are_refused():
    feats = RandomFourierFeatures(PENDULUM, 8, seed=0)
    with pytest.raises(
        ValueError,
        match=r"built for system 'pendulum' with state width 2, but the env's 'state' has width 4",
    ):
        _ = TransformedEnv(make_env("cartpole", num_envs=2), feats).observation_spec
    with pytest.raises(ValueError, match=r"expects states of width 2 and actions of width 1"):
        feats.phi(torch.zeros(3, 4), torch.zeros(3, 1))
    with pytest.raises(ValueError, match=r"z must have width obs_dim = 3"):
        feats.feature_map(torch.zeros(3, 5))


# ---------------------------------------------------------------------- per-coordinate bandwidths
def _ard_kernel(x, y, bandwidth, scale):
    d = (x[:, None, :] - y[None, :, :]) / (bandwidth * scale)
    return torch.exp(-0.5 * (d**2).sum(-1))


def test_coordinate_scale_gives_the_ard_kernel_for_random_features():
    system = plane_system()
    scale = torch.tensor([0.5, 3.0], dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(300, 2, generator=gen, dtype=torch.float64) * scale
    y = x + 0.7 * torch.randn(300, 2, generator=gen, dtype=torch.float64) * scale
    exact = _ard_kernel(x, y, 1.2, scale).diagonal()
    errs = {}
    for m in (256, 4096):
        rff = RandomFourierFeatures(
            system, m, bandwidth=1.2, coordinate_scale=scale, seed=3, dtype=torch.float64
        )
        approx = (2.0 / m) * (rff.feature_map(x) * rff.feature_map(y)).sum(-1)
        errs[m] = float(((approx - exact) ** 2).mean().sqrt())
    assert errs[4096] < 1.5 / math.sqrt(4096)
    assert errs[256] > 2 * errs[4096]  # the Monte-Carlo error shrinks like m^-1/2
    # the isotropic kernel would be far off: the scale matters
    assert float((exact - _ard_kernel(x, y, 1.2, torch.ones(2)).diagonal()).abs().mean()) > 0.1


@pytest.mark.parametrize("alpha", [0.0, 0.4])
def test_coordinate_scale_features_equal_unscaled_features_of_z_over_c(alpha):
    system = plane_system()
    scale = [0.5, 2.0]
    z = torch.randn(50, 2, dtype=torch.float64)
    c = torch.tensor(scale, dtype=torch.float64)
    kw = dict(bandwidth=0.7, alpha=alpha, seed=5, dtype=torch.float64)
    scaled = RandomFourierFeatures(system, 64, coordinate_scale=scale, **kw)
    plain = RandomFourierFeatures(system, 64, **kw)
    torch.testing.assert_close(scaled.feature_map(z), plain.feature_map(z / c))
    nys = NystromFeatures(system, 40, num_landmarks=60, coordinate_scale=scale, **kw)
    ref = NystromFeatures(system, 40, landmarks=nys.landmarks / c, **kw)
    torch.testing.assert_close(nys.feature_map(z), ref.feature_map(z / c), rtol=1e-6, atol=1e-8)


def test_nystrom_with_coordinate_scale_is_exact_on_the_landmarks():
    scale = torch.tensor([0.5, 2.0], dtype=torch.float64)
    nys = NystromFeatures(plane_system(), 100, num_landmarks=100, bandwidth=0.3,
                          coordinate_scale=scale, seed=0, dtype=torch.float64)  # fmt: skip
    x = nys.landmarks
    phi = nys.kernel_features(x)
    torch.testing.assert_close(phi @ phi.T, _ard_kernel(x, x, 0.3, scale), atol=1e-8, rtol=0)


@pytest.mark.parametrize("scale", [[1.0], [1.0, 0.0], [1.0, float("inf")], "wide"])
def test_bad_coordinate_scale_is_refused(scale):
    with pytest.raises(ValueError, match="coordinate_scale must be 2 positive finite numbers"):
        RandomFourierFeatures(plane_system(), 8, coordinate_scale=scale)
