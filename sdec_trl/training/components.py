"""Components more than one training pipeline builds from a config."""

from __future__ import annotations

import warnings

import torch

from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures

__all__ = ["make_features", "warmup_landmarks"]

#: below this share of the kernel at a system's initial states (``kernel_captured``), Nystrom
#: landmarks miss the region the policy starts in (the drone's observation box: 0.02; every
#: built-in recipe: 0.26 or more)
MIN_KERNEL_CAPTURED = 0.1


def make_features(config, system, num_features: int | None = None):
    """The feature transform a config asks for (``features`` = ``rff`` or ``nystrom``).

    Nystrom landmarks default to as many as features (the authors' choice); a floored-eigenvalue
    warning of the construction is re-emitted once from here. ``num_features`` overrides the
    config's count (independent critic heads draw one block per head).
    """
    m = config.num_features if num_features is None else num_features
    if config.features not in ("rff", "nystrom"):
        raise ValueError(f"features must be 'rff' or 'nystrom' here, got {config.features!r}.")
    common = {
        "bandwidth": config.bandwidth,
        "alpha": config.kernel_alpha,
        "coordinate_scale": config.bandwidth_scales,
        "seed": config.seed + 1,
    }
    if config.features == "rff":
        return RandomFourierFeatures(system, m, **common)
    n = config.num_landmarks or m
    if getattr(config, "landmark_source", "box") == "warmup":
        # placeholders, replaced by points of the warm-up frames before the first update
        # (SACTrainer._landmarks_from_warmup): no box needed, nothing to warn about
        gen = torch.Generator().manual_seed(config.seed + 1)
        placeholder = torch.randn(n, system.obs_dim, generator=gen, dtype=torch.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return NystromFeatures(system, m, landmarks=placeholder, **common)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        features = NystromFeatures(system, m, num_landmarks=n, box=config.landmark_box, **common)
    for w in caught:
        warnings.warn(str(w.message), w.category, stacklevel=2)
    _check_landmark_coverage(features, system, config.seed)
    return features


@torch.no_grad()
def warmup_landmarks(features, state: torch.Tensor, action: torch.Tensor, seed: int):
    """Landmarks for ``landmark_source="warmup"``: ``num_landmarks`` of the points
    ``z = obs(f(s, a))`` of the frames ``(state, action)`` drawn uniformly without replacement
    (with a :class:`~sdec_trl.transforms.SymmetrizedFeatures`, the points' reflections ``D z``
    join the pool: the symmetrized features evaluate the landmarks' kernel at ``z`` and
    ``D z``), as kernel arguments, for ``NystromFeatures.set_landmarks``.

    Args:
        features: the critic's features (Nystrom, or symmetrized Nystrom).
        state, action: ``[N, state_dim]``, ``[N, action_dim]`` frames (the warm-up's).
        seed (int): seed of the draw.

    Returns:
        ``(nystrom, landmarks)``: the Nystrom transform to rebuild and its new landmarks.
    """
    nystrom = getattr(features, "inner", features)
    z = features.next_point(state, action)
    if nystrom is not features:
        z = torch.cat([z, features.reflect(z)])
    if z.shape[0] < nystrom.num_landmarks:
        raise ValueError(
            f"warmup_landmarks needs at least num_landmarks = {nystrom.num_landmarks} points, "
            f"got {z.shape[0]}."
        )
    gen = torch.Generator().manual_seed(seed)
    pick = torch.randperm(z.shape[0], generator=gen)[: nystrom.num_landmarks]
    return nystrom, nystrom.kernel_argument(z[pick].double())


def _check_landmark_coverage(features, system, seed: int, samples: int = 1024) -> None:
    """Warn when the landmarks leave the system's initial states uncovered (finding 28): far
    from every landmark the Nystrom features are nearly zero and the critic cannot fit there."""
    gen = torch.Generator().manual_seed(seed)
    state = system.sample_initial_state(samples, gen)
    middle = (system.action_low + system.action_high) / 2.0
    action = middle.to(state).expand(samples, -1)
    captured = features.coverage(state, action)["kernel_captured"]
    if captured < MIN_KERNEL_CAPTURED:
        warnings.warn(
            f"NystromFeatures: the landmarks reproduce {captured:.1%} of the kernel at system "
            f"{system.name!r}'s initial states (features there are nearly zero): the landmark "
            "box is far larger than the region visited. Draw them from a box about that region "
            "(landmark_low / landmark_high, --landmark-low / --landmark-high), use more "
            "landmarks or a larger bandwidth (benchmarks/RESULTS.md, finding 28).",
            UserWarning,
            stacklevel=3,
        )
