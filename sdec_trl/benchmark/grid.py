"""The benchmark's grid: methods, scales and the trials of the paper's table and sweeps.

A :class:`Trial` is one run: a system, a noise level, a method, a seed and the settings that
differ from the method's defaults (the scale's budget, a sweep's feature count or alpha). The
grid of a scale is the union of its *studies*, with trials shared between studies counted once:

- ``table``: every method on every (system, sigma) and seed, the paper's Table I;
- ``noise``: every method on the pendulum at sigma in {0, 1, 2, 3} (the noise-sweep figure);
- ``features``: SDEC with random features and with Nystrom at several feature counts ``m`` on
  the noisy drone and the pendulum (the feature-dimension figure);
- ``alpha``: SDEC with each feature kind at several ``alpha`` (the alpha figures).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "CONTROLLER_METHODS",
    "METHODS",
    "PAPER_TABLE",
    "SCALES",
    "TRAINED_METHODS",
    "Scale",
    "Trial",
    "build_grid",
]

#: trained methods: ``name -> (algorithm, settings that define the method)``
TRAINED_METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "sdec-rff": ("sac", {"features": "rff"}),
    "sdec-nystrom": ("sac", {"features": "nystrom"}),
    "sac": ("sac", {"features": "mlp"}),
    "npg": ("npg", {"features": "rff"}),
    "dkuc": ("dkuc", {}),
}
#: the model-based controllers of :func:`sdec_trl.baselines.make_controller`
CONTROLLER_METHODS = ("lqr", "ilqr", "ilqr-mpc", "energy", "cem-mpc", "dp")
#: every method, in the order of the table's rows (the paper's first)
METHODS = (*TRAINED_METHODS, *CONTROLLER_METHODS)

#: the paper's Table I (docs/systems.md): ``(method, system, sigma) -> "mean +- std"``
PAPER_TABLE: dict[tuple[str, str, float], str] = {}
_PAPER_ROWS = {
    "sdec-rff": [
        "-279 +- 175",
        "-240 +- 173",
        "-0.793 +- 0.190",
        "-3.883 +- 0.283",
        "-5.074 +- 2.023",
        "-7.423 +- 2.549",
        "-212 +- 116",
        "-211 +- 93",
    ],
    "sdec-nystrom": [
        "-245 +- 174",
        "-225 +- 156",
        "-2.635 +- 1.072",
        "-3.880 +- 1.192",
        "-2.315 +- 0.323",
        "-4.424 +- 0.924",
        "-216 +- 118",
        "-207 +- 90",
    ],
    "ilqr": [
        "-1084 +- 544",
        "-1191 +- 415",
        "-429.6 +- 113.8",
        "-1339 +- 605",
        "-0.973 +- 0.841",
        "753.7 +- 119.7 (sic)",
        "-430 +- 87.3",
        "-705 +- 59",
    ],
    "dkuc": [
        "-1090 +- 436",
        "-1021 +- 546",
        "-446.0 +- 54.2",
        "-330.8 +- 140.1",
        "-750.8 +- 427.7",
        "-867.0 +- 94.9",
        "-486 +- 189",
        "-774 +- 309",
    ],
    "energy": [
        "-895.8 +- 128",
        "-1604 +- 288",
        "-0.797 +- 0.588",
        "-16.63 +- 5.62",
        "-322.9 +- 14.6",
        "-339.8 +- 35.3",
        "-779 +- 247",
        "-694 +- 91",
    ],
    "sac": [
        "-250 +- 173",
        "-261 +- 179",
        "-0.295 +- 0.132",
        "-0.751 +- 0.458",
        "-10.87 +- 12.15",
        "-20.06 +- 14.82",
        "-206 +- 100",
        "-214 +- 96",
    ],
}
for _method, _cells in _PAPER_ROWS.items():
    for _i, _cell in enumerate(_cells):
        _system = ("pendulum", "pendubot", "quadrotor2d", "cartpole")[_i // 2]
        PAPER_TABLE[(_method, _system, float(_i % 2))] = _cell


@dataclass(frozen=True)
class Trial:
    """One run of the benchmark.

    Attributes:
        system: a built-in system name.
        sigma: the noise level.
        method: a name of :data:`METHODS`.
        seed: the training seed (controllers: 0; they are deterministic).
        settings: ``(field, value)`` pairs applied to the method's config (trained methods) or
            its controller options, sorted.
        eval_episodes: episodes of the evaluation (50: the protocol).
        studies: the studies the trial belongs to (``table``, ``noise``, ``features``,
            ``alpha``); not part of its identity.
    """

    system: str
    sigma: float
    method: str
    seed: int = 0
    settings: tuple[tuple[str, Any], ...] = ()
    eval_episodes: int = 50
    studies: frozenset = field(default=frozenset(), compare=False, hash=False)

    @property
    def trained(self) -> bool:
        return self.method in TRAINED_METHODS

    @property
    def name(self) -> str:
        """The run folder's name: readable, and unique for the settings."""
        base = f"{self.system}_sigma{self.sigma:g}_{self.method}_seed{self.seed}"
        if not self.settings and self.eval_episodes == 50:
            return base
        blob = json.dumps([list(self.settings), self.eval_episodes], default=str)
        return f"{base}_{hashlib.sha1(blob.encode()).hexdigest()[:8]}"

    def options(self) -> dict[str, Any]:
        return {k: (tuple(v) if isinstance(v, list) else v) for k, v in self.settings}

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["settings"] = dict(self.settings)
        out["studies"] = sorted(self.studies)
        return out


def _freeze(settings: dict[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in settings.items()))


@dataclass(frozen=True)
class Scale:
    """A size of the benchmark: its axes, budgets and sweeps.

    Attributes:
        systems, sigmas, seeds, methods: the table's axes.
        budgets: per trained method (or ``"*"``), settings applied on top of the recipe.
        controller_options: per controller, options on top of its defaults.
        eval_episodes: episodes per evaluation (50 everywhere but ``smoke``).
        noise_sigmas: the noise sweep's levels (pendulum); empty: no sweep.
        feature_counts: the feature sweep's ``m``; feature_systems: its (system, sigma).
        alphas: the alpha sweep's values (on the first of ``feature_systems``).
        trajectory_system: the system of the trajectory figure.
    """

    systems: tuple[str, ...]
    sigmas: tuple[float, ...]
    seeds: tuple[int, ...]
    methods: tuple[str, ...] = METHODS
    budgets: dict[str, dict[str, Any]] = field(default_factory=dict)
    controller_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    eval_episodes: int = 50
    noise_sigmas: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0)
    feature_counts: tuple[int, ...] = (64, 256, 1024, 4096)
    feature_systems: tuple[tuple[str, float], ...] = (("quadrotor2d", 1.0), ("pendulum", 1.0))
    alphas: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75)
    trajectory_system: str = "quadrotor2d"


_SMOKE_SAC = {
    "total_steps": 1200,
    "warmup_steps": 400,
    "eval_every": 600,
    "num_features": 64,
    "batch_size": 64,
    "actor_hidden": (64, 64),
    "critic_hidden": (64, 64),
    "compile": False,
}
#: the scales of ``sdec-trl benchmark --scale``
SCALES: dict[str, Scale] = {
    # a minute on 2 cores (the tests): the pendulum only, tiny budgets, 4 episodes
    "smoke": Scale(
        systems=("pendulum",),
        sigmas=(0.0, 1.0),
        seeds=(0,),
        budgets={
            "sdec-rff": _SMOKE_SAC,
            "sdec-nystrom": _SMOKE_SAC,
            "sac": _SMOKE_SAC,
            "npg": {
                "total_steps": 2000,
                "num_envs": 20,
                "samples_per_iteration": 500,
                "eval_every": 1000,
                "num_features": 32,
                "action_resolution": 5,
                "lspe_iterations": 50,
            },
            "dkuc": {
                "total_steps": 1500,
                "warmup_steps": 800,
                "eval_every": 750,
                "lift_dim": 8,
                "lift_hidden": (32,),
                "mpc_horizon": 10,
            },
        },
        controller_options={
            "ilqr": {"max_iter": 10, "initial_guess": "target"},
            "ilqr-mpc": {"initial_iterations": 5, "horizon": 10},
            "cem-mpc": {"horizon": 15, "samples": 64, "iterations": 2, "elites": 8},
            "dp": {"grid": (41, 41), "actions": 9},
        },
        eval_episodes=4,
        noise_sigmas=(0.0, 1.0),
        feature_counts=(32, 64),
        feature_systems=(("pendulum", 1.0),),
        alphas=(0.0, 0.5),
        trajectory_system="pendulum",
    ),
    # about an hour on 2 cores: every system and method, one seed, 10k-step training runs;
    # the feature and alpha sweeps on the noisy pendulum (the drone's, at batch 1024, are
    # the paper scale's)
    "quick": Scale(
        systems=("pendulum", "pendubot", "quadrotor2d", "cartpole"),
        sigmas=(0.0, 1.0),
        seeds=(0,),
        budgets={
            "*": {"total_steps": 10_000, "eval_every": 2_500},
            # Algorithm 1 (on-policy, cheap steps) at 5x the others' budget: on the pendulum
            # its evaluations at 40k and 100k steps differed by 1-2 (quick table, 2026-12-16),
            # while the drone's 100k steps took 965 s of the table's 3.9 CPU-hours
            "npg": {"total_steps": 50_000, "eval_every": 10_000},
        },
        feature_counts=(64, 256, 1024),
        feature_systems=(("pendulum", 1.0),),
        alphas=(0.0, 0.5),
        trajectory_system="quadrotor2d",
    ),
    # the paper's budgets and feature counts (days of CPU on one machine: use --address)
    "paper": Scale(
        systems=("pendulum", "pendubot", "quadrotor2d", "cartpole"),
        sigmas=(0.0, 1.0),
        seeds=(0, 1, 2, 3),
        budgets={
            "*": {"total_steps": 200_000, "eval_every": 10_000},
            "npg": {"total_steps": 400_000, "eval_every": 20_000},
        },
    ),
}
#: the paper's feature counts and budgets per system (docs/systems.md)
_PAPER_FEATURES = {"pendulum": 512, "pendubot": 4096, "quadrotor2d": 4096, "cartpole": 8192}
_PAPER_STEPS = {"pendulum": 80_000}


@functools.cache
def _applicable(method: str, system: str) -> bool:
    if method in CONTROLLER_METHODS:
        from sdec_trl.baselines import controller_applies
        from sdec_trl.systems import make_system

        return controller_applies(method, make_system(system))
    return True


def _alpha_bandwidth(method: str, system: str) -> dict[str, Any]:
    """The alpha sweep runs at bandwidth 1 (where it was measured) whatever the recipe's: the
    feature scale grows as ``exp(alpha^2 |z|^2 / (2 (1 - alpha^2) bandwidth^2))``, and at the
    pendulum's random-feature bandwidth of 0.5 the critic diverges from alpha = 0.5 on."""
    from sdec_trl.training.recipes import make_config

    algo, fixed = TRAINED_METHODS[method]
    if make_config(algo, system=system, **fixed).bandwidth == 1.0:
        return {}  # the run's own: the alpha = 0 point stays the table's trial
    return {"bandwidth": 1.0}


def _budget(scale_name: str, scale: Scale, method: str, system: str) -> dict[str, Any]:
    out = dict(scale.budgets.get("*", {}))
    out.update(scale.budgets.get(method, {}))
    if scale_name == "paper" and method in TRAINED_METHODS:
        if method in ("sdec-rff", "sdec-nystrom", "npg"):
            out["num_features"] = _PAPER_FEATURES[system]
        if method != "npg" and system in _PAPER_STEPS:
            out["total_steps"] = _PAPER_STEPS[system]
    return out


def build_grid(
    scale: str = "smoke",
    *,
    systems=None,
    sigmas=None,
    seeds=None,
    methods=None,
    studies=("table", "noise", "features", "alpha"),
    overrides: dict[str, dict[str, Any]] | None = None,
) -> list[Trial]:
    """The trials of a scale, with any axis narrowed or any setting overridden.

    Args:
        scale (str): ``"smoke"``, ``"quick"`` or ``"paper"``.
        systems, sigmas, seeds, methods (sequences, optional): replace the scale's axes (the
            sweeps keep their own systems and levels but only the given methods).
        studies (sequence of str, optional): which of ``table``, ``noise``, ``features``,
            ``alpha`` to include.
        overrides (dict, optional): ``method (or "*") -> settings`` applied last (config fields
            of a trained method, options of a controller).

    Returns:
        The trials, each once, in a stable order.

    Examples:
        >>> from sdec_trl.benchmark import build_grid
        >>> trials = build_grid("smoke", methods=["lqr", "sdec-rff"], studies=["table"])
        >>> sorted({(t.method, t.sigma) for t in trials})
        [('lqr', 0.0), ('lqr', 1.0), ('sdec-rff', 0.0), ('sdec-rff', 1.0)]
    """
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; expected one of {sorted(SCALES)}.")
    sc = SCALES[scale]
    methods = tuple(sc.methods if methods is None else methods)
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; expected some of {list(METHODS)}.")
    bad = sorted(set(studies) - {"table", "noise", "features", "alpha"})
    if bad:
        raise ValueError(f"unknown studies {bad}; expected table, noise, features, alpha.")
    systems = tuple(sc.systems if systems is None else systems)
    sigmas = tuple(float(s) for s in (sc.sigmas if sigmas is None else sigmas))
    seeds = tuple(int(s) for s in (sc.seeds if seeds is None else seeds))
    overrides = overrides or {}
    trials: dict[Trial, set] = {}

    def add(system, sigma, method, seed, extra=None, study="table"):
        if not _applicable(method, system):
            return
        if method in TRAINED_METHODS:
            settings = _budget(scale, sc, method, system)
        else:
            settings = dict(sc.controller_options.get(method, {}))
            seed = 0
        settings.update(extra or {})
        settings.update(overrides.get("*", {}) if method in TRAINED_METHODS else {})
        settings.update(overrides.get(method, {}))
        trial = Trial(system, float(sigma), method, seed, _freeze(settings), sc.eval_episodes)
        trials.setdefault(trial, set()).add(study)

    if "table" in studies:
        for system in systems:
            for sigma in sigmas:
                for method in methods:
                    for seed in seeds:
                        add(system, sigma, method, seed)
    if "noise" in studies:
        for sigma in sc.noise_sigmas:
            for method in methods:
                for seed in seeds:
                    add("pendulum", sigma, method, seed, study="noise")
    sdec = [m for m in ("sdec-rff", "sdec-nystrom") if m in methods]
    if "features" in studies:
        for system, sigma in sc.feature_systems:
            for m in sc.feature_counts:
                for method in sdec:
                    for seed in seeds:
                        add(system, sigma, method, seed, {"num_features": m}, "features")
    if "alpha" in studies and sc.feature_systems:
        system, sigma = sc.feature_systems[0]
        pinned = {method: _alpha_bandwidth(method, system) for method in sdec}
        for alpha in sc.alphas:
            for method in sdec:
                settings = {**pinned[method], **({"kernel_alpha": alpha} if alpha else {})}
                for seed in seeds:
                    add(system, sigma, method, seed, settings, "alpha")
    return [dataclasses.replace(t, studies=frozenset(s)) for t, s in trials.items()]
