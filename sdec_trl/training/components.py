"""Components more than one training pipeline builds from a config."""

from __future__ import annotations

import warnings

from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures

__all__ = ["make_features"]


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
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        features = NystromFeatures(
            system,
            m,
            num_landmarks=config.num_landmarks or m,
            box=config.landmark_box,
            **common,
        )
    for w in caught:
        warnings.warn(str(w.message), w.category, stacklevel=2)
    return features
