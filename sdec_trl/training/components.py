"""Components more than one training pipeline builds from a config."""

from __future__ import annotations

import warnings

from sdec_trl.transforms import NystromFeatures, RandomFourierFeatures

__all__ = ["make_features"]


def make_features(config, system):
    """The feature transform a config asks for (``features`` = ``rff`` or ``nystrom``).

    Nystrom landmarks default to as many as features (the authors' choice); a floored-eigenvalue
    warning of the construction is re-emitted once from here.
    """
    if config.features not in ("rff", "nystrom"):
        raise ValueError(f"features must be 'rff' or 'nystrom' here, got {config.features!r}.")
    common = {
        "bandwidth": config.bandwidth,
        "alpha": config.kernel_alpha,
        "coordinate_scale": config.bandwidth_scales,
        "seed": config.seed + 1,
    }
    if config.features == "rff":
        return RandomFourierFeatures(system, config.num_features, **common)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        features = NystromFeatures(
            system,
            config.num_features,
            num_landmarks=config.num_landmarks or config.num_features,
            **common,
        )
    for w in caught:
        warnings.warn(str(w.message), w.category, stacklevel=2)
    return features
