"""Per-system recipes: the settings measured best so far on each built-in system, in one table.

A config built by :func:`make_config` (what ``sdec-trl train`` does) takes, in this order, the
dataclass defaults (measured on the pendulum), then the recipe of its system for the algorithm
and the feature kind, then whatever the caller passes: every flag still overrides. The run's
``config.json`` stores the values that were used; ``sdec-trl train --help`` prints the table.
A plain ``SACConfig(system=...)`` is the dataclass defaults alone, with no recipe.

Each entry of :data:`RECIPES` maps ``algo -> system -> kind -> {field: value}``, where ``kind`` is
a feature kind (``rff``, ``nystrom``, ``mlp``) or ``"*"`` for every kind (the kind's own entry
wins over ``"*"``), or a pair ``(kind, sigma)``: settings for that noise level only, over the
kind's (a setting measured better at one noise level and not at the other). Why each value is
what it is, with the runs that measured it, is in benchmarks/RESULTS.md ("Why SDEC-SAC fails
beyond the pendulum", finding 7).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from sdec_trl.systems.quadrotor2d import NEAR_OBSERVATION_BOX
from sdec_trl.training.config import TrainConfig
from sdec_trl.training.registry import get_algorithm

__all__ = ["RECIPES", "make_config", "recipe", "recipes_help"]

#: the drone's training problem for the spectral critics (findings 17 and 18)
_DRONE_COSTED = {
    "terminate": True,
    "failure_reward": -300.0,
    "training_cost": 300.0,
    "failure_region": "near",
}

#: the drone's random-feature recipe (findings 25 and 26; why, at its entry below)
_DRONE_RFF = dict(_DRONE_COSTED, value_prior=True, target_entropy=-6.0, lr_decay=0.1)

#: three restarts, the one deployed chosen on the validation starts of seed 7 (findings 52-55)
_BEST_OF_THREE = {"restarts": 3, "validation_seed": 7}

#: ``algo -> system -> feature kind (or "*", or a pair (kind, sigma)) -> settings``.
RECIPES: dict[str, dict[str, dict[str | tuple[str, float], dict[str, Any]]]] = {
    "sac": {
        # the defaults were measured here (benchmarks/RESULTS.md, "SDEC-SAC on the pendulum");
        # random features: 2048 at bandwidth 0.5 resolve the choice of swing the 512 at
        # bandwidth 1 get wrong from a fifth of the starts: on validation starts (--eval-seed 7)
        # -143.1 -> -138.8, -141.6 -> -139.4 (sigma 0, seeds 1, 2), -142.4 -> -138.1 (sigma 1,
        # seed 1) against the DP optimum's -134.4, at 1.25 times the wall-clock (finding 13)
        "pendulum": {"rff": {"num_features": 2048, "bandwidth": 0.5}},
        # failure termination (falls end the episode) and velocity bandwidths 2 and 3: the
        # critic's over-estimation drops from +120 to +2 at the start states and the 20k-step
        # return from -297 to -19 .. -43 (2 seeds); independent heads stop the upward drift
        # of Q that remains (30k steps, seed 0: sigma 0 -741 -> -13.1, sigma 1 -22.5 -> -20.3);
        # the paper's -0.79 / -3.88 are not reached yet; the value cap (targets clipped at 0,
        # the bound of a cost) stops the slides that remained: on validation starts at 30k
        # steps -181.7 -> -15.5 and -12.9 -> -8.6 (sigma 0, seeds 1, 2), -16.2 -> -13.1
        # (sigma 1), Nystrom -15.2 -> -14.5, and no collapse to 60k (finding 14)
        # random features: after 20,000 frames of the SGD critic, its heads solved by least
        # squares on the last 5,000 frames after every round (critic_fit="lstsq"): at 50k
        # steps, chosen on validation starts (--eval-seed 7, --validation-seed 8, seeds 3,
        # 4, sigma 0) -6.96 / -7.74 against the SGD critic's -12.93 / -9.26 (finding 21);
        # and the reflection symmetry (symmetry: an invariant critic, an equivariant actor):
        # the same seeds and starts, 50k, chosen -6.46 / -4.92 against -8.10 / -8.77 the
        # same day, at about 1.4 times the wall-clock (finding 36); on the protocol (3 seeds,
        # 50k, chosen on validation starts) -6.63 / -9.94 against -8.56 / -11.94 (finding 46)
        "pendubot": {
            "rff": {
                "terminate": True,
                "bandwidth_scales": (1.0, 1.0, 1.0, 1.0, 2.0, 3.0),
                "independent_heads": True,
                "value_cap": True,
                "critic_fit": "lstsq",
                "critic_fit_after": 20_000,
                "symmetry": True,
            },
            # and at sigma 1 three restarts, the one deployed chosen on validation starts of
            # seed 7 (as the drone's; 150k steps in all): on own seeds 3-6 (eval seed 7,
            # validation seed 8, 50k) one run deploys -11.25, the best of three on validation
            # starts -9.89 (simulated over the four seeds' triples; the rule set before the runs
            # reported); on the protocol -9.28 against one run's -10.08 the same day (finding 55)
            ("rff", 1.0): _BEST_OF_THREE,
            # and at sigma 0 as well: on own seeds 3-6 (the same starts, 50k) one run deploys
            # -5.43, the best of three on validation starts -4.87 (simulated over the four
            # seeds' triples, the rule set before the runs); on the protocol -5.74 against
            # restart 0's -6.19 the same day (finding 59)
            ("rff", 0.0): _BEST_OF_THREE,
            # Nystrom: the same least-squares phase after 20k; on the protocol (3 seeds, 50k,
            # chosen on validation starts) -8.31 / -11.7 against SGD's -10.69 / -13.28 at 30k
            # (sigma 0 / 1; finding 24); and the reflection symmetry, as the random features
            # have it: on own seeds 3, 4 (eval seed 7, validation seed 8, 50k) chosen -5.43 /
            # -5.34 against -6.83 / -8.70 without it at sigma 0, -9.66 / -10.78 against
            # -11.51 / -12.41 at sigma 1, at 1.3-1.7 times the wall-clock (each rule set
            # before its runs reported); on the protocol at sigma 0 (3 seeds, 50k, chosen on
            # validation starts) -5.14 against -8.31 (finding 59; sigma 1: finding 60)
            "nystrom": {
                "terminate": True,
                "bandwidth_scales": (1.0, 1.0, 1.0, 1.0, 2.0, 3.0),
                "value_cap": True,
                "critic_fit": "lstsq",
                "critic_fit_after": 20_000,
                "symmetry": True,
            },
            # and three restarts, as the random features: on own seeds 3-6 (the same starts,
            # 50k, with the symmetry) one run deploys -5.77 at sigma 0 and -10.61 at sigma 1,
            # the best of three on validation starts -5.29 and -9.75 (simulated over the four
            # seeds' triples, each rule set before its last runs); on the protocol -4.93 and
            # -9.02 against one run's -5.14 and -9.26 (finding 60)
            ("nystrom", 0.0): _BEST_OF_THREE,
            # and at sigma 1 the landmarks drawn from the warm-up frames (landmark_source, as
            # the cart-pole's; session 44, the rule set before its runs): on own seeds 3, 4
            # (eval seed 7, validation seed 8, 50k, one run) chosen -9.88 / -9.15 against the
            # box's -9.66 / -10.78; on the protocol worse, -9.75 against the box's -9.02 (finding
            # 64: the box already covered 90-93 % of the kernel there); kept on own seeds 3-6
            # (session 45, a rule set before seeds 5, 6 ran): mean chosen -10.30 against the
            # box's -10.61, two seeds better and two worse, within noise (finding 65); sigma 0
            # keeps the box
            ("nystrom", 1.0): dict(_BEST_OF_THREE, landmark_source="warmup"),
        },
        # random features: the actor's loss through 50 steps of the model before the critic
        # (actor_horizon; one second, over which the pole's unstable mode grows 200-fold): an
        # actor trained from near-upright starts then holds the pole as LQR does, where the
        # one-step actor drops it within 45-113 steps; on own starts (seed 3, --eval-seed 7)
        # -568 to -593 from 10k on against the one-step actor's best -686 in 30k; on the
        # protocol (3 seeds, 15k, chosen on validation starts) -704.7 against -799.4 (20k) at
        # sigma 0 and -710.3 against -787.1 at sigma 1 (finding 37); an update costs 20 times
        # the one-step actor's and a fresh machine's first compiles for about 6 minutes
        # (benchmarks/first_compile.py --horizons)
        # Nystrom: the same (session 41, the rule set before its runs): on own seeds 3, 4
        # (sigma 0, 15k, eval seed 7, validation seed 8) chosen -678.6 / -679.3 against the
        # one-step actor's -723.4 / -711.1, last -735.1 / -744.3 against -878.7 / -902.9; on
        # the protocol -764.7 / -749.9 (sigma 0 / 1) against -834.8 / -863.1 (finding 62).
        # And its landmarks drawn from the warm-up frames (landmark_source; session 43, the
        # rule set before its runs): the observation box's reproduce 38-47 % of the kernel at
        # the visited points, these 88-99 % during training; on the same own seeds chosen
        # -572.8 / -647.3 against -678.6 / -679.3, last -573.5 / -616.9 against -735.1 /
        # -744.3: the evaluations now improve with training instead of falling; on the
        # protocol -672.2 / -705.0 (sigma 0 / 1) against -764.7 / -749.9 (finding 63).
        # The budget (not a recipe setting: the benchmark's total_steps) is 30k for both kinds
        # since session 45, on the same own seeds: chosen -565.8 / -590.4 (Nystrom / random
        # features) against -610.1 / -651.4 at 15k; the protocol at 30k not run yet (findings
        # 66, 67)
        "cartpole": {
            "rff": {"actor_horizon": 50},
            "nystrom": {"actor_horizon": 50, "landmark_source": "warmup"},
        },
        # random features and Nystrom: a regularising cost in the training reward (300 times
        # the LQR's extra weights: velocities, attitude, rate, thrust about the hover) and the
        # "near" failure region priced at -300. The drone's reward has no curvature in the
        # action, so near the hover no fitted critic ranks the actions (finding 17); with the
        # cost, 512 features (batch 256) reach -8.6 and -45.8 at 20k steps on validation starts
        # (--eval-seed 7, seeds 1, 2), against -500 to -2000 without it and -400 to -800 for
        # the authors' settings (4096 features, batch 1024, reward x10), which ran at 14
        # updates/s. Nystrom with the same settings reaches -24 and -28 (its checkpoints chosen
        # on validation starts, finding 18; its last ones come apart: -90, -2485 at 20k),
        # against -1724 / -2721 with the authors' settings at 10k (one seed, the protocol).
        # Random features also take the LQR cost-to-go of that costed problem as a known part
        # of the value (value_prior): the critic's action ranking at the hover is then the
        # LQR's from the first update; on the protocol (3 seeds, 40k, chosen on validation
        # starts, before the target entropy below) -1.61 / -2.63 against -3.91 / -4.47, last
        # checkpoints -1.99 / -3.22 against -9.86 / -9.26 (finding 25); with Nystrom features
        # on landmarks from the observation box it did not help (-77 / -251 at 20k on
        # validation starts, seeds 1, 2, sigma 0; finding 28 found why). And
        # a lower target entropy (-6, the default -2): on validation starts (seeds 1, 2, 20k)
        # best / last -1.09 / -1.22 and -0.75 / -1.86 against -3.28 / -4.35 and -1.26 / -2.13
        # at sigma 0, -6.11 / -7.13 and -2.80 / -2.80 against -5.50 / -5.50 and -2.91 / -2.91
        # at sigma 1; on the protocol, chosen, -1.16 / -2.80, last checkpoints -3.28 / -3.35
        # (finding 25). And learning rates decaying to 0.1x over the run (lr_decay): on
        # validation starts at 40k (own seeds 3, 4, sigma 0 and 1) mean best / last -2.09 /
        # -4.05 against -2.57 / -5.06, three of four last checkpoints better; on the protocol
        # (3 seeds, 40k, chosen) -1.02 / -3.23 against -1.16 / -2.80, last -1.55 / -3.63
        # against -3.28 / -3.35 (finding 26). And the deployed policy an average of the
        # actor's iterates (actor_average, a time constant of about 3,300 updates; the training
        # itself is unchanged): on validation starts (own seeds 3, 4, sigma 0 and 1, 40k) mean
        # best / last -1.96 / -3.36 against -2.09 / -4.05; sigma 0 -0.84 / -3.27 against -1.23
        # / -4.80, sigma 1 slightly worse, -3.08 / -3.46 against -2.96 / -3.31 (finding 30).
        # And the reflection symmetry (symmetry): on validation starts (own seeds 3, 4, 40k)
        # the same deployed policies at sigma 0 (chosen -0.86 against -0.84), steadier curves
        # and better last checkpoints (-1.46 against -3.27), at sigma 1 best / last -2.67 /
        # -2.82 against -3.08 / -3.46 (finding 38; adopted on those runs); own seeds 5, 6
        # (sigma 0) alike, chosen -0.71 against -0.71. On the protocol (3 seeds, 40k, chosen)
        # -2.11 / -2.92 against -1.05 / -3.18: at sigma 0 one seed never learns the hover
        # (-4.41) (finding 40); own seeds 5, 6 at sigma 1 chosen -2.30 against -4.65 (finding
        # 43). A tenth of the training cost (30): better at sigma 0 on own seeds 3, 4 (-0.45
        # against -0.86), far worse on seeds 5, 6 (-12.3 against -0.71) and at sigma 1 (-7.9
        # against -2.7; finding 44). And three restarts, the one deployed chosen on validation
        # starts of seed 7 (restarts, validation_seed; 3 x the steps and the wall-clock): one
        # run's outcome depends on its feature draw as much as on the rest of its seed
        # (finding 51) and its validation return tells a stuck run from a good one; on own
        # seeds (eval seed 7, validation seed 8, 40k) the better of two runs on validation
        # starts, chosen -0.62 against one run's -1.16 at sigma 0 (seeds 3-10 in pairs) and
        # -2.25 against -2.49 at sigma 1 (seeds 3-6; finding 52)
        "quadrotor2d": {
            "rff": dict(_DRONE_RFF, actor_average=0.0003, symmetry=True, **_BEST_OF_THREE),
            # Not the actor's loss through ten model steps (actor_horizon 10; 0.08 s), at two
            # to five times the wall-clock: on validation starts at sigma 0 (own seeds 3-10,
            # 40k) chosen mean -1.09 against -1.16 (better on seeds 3, 4, 6, 7, worse on 8-10),
            # last -2.95 against -5.35 (one collapse without it, -29.9); on the protocol -2.74
            # against -2.11 (finding 49); at sigma 1 neutral on own seeds 3, 4 (findings 48-50)
            # Nystrom: the random features' recipe with its landmarks drawn from a box about the
            # "near" region instead of the observation box (1,400 times the volume), where 512
            # landmarks leave the hover nearly uncovered (training feature rms 0.005-0.010 against
            # 0.041); on validation starts (own seeds 3, 4, sigma 0, 20k) best / last -1.23 /
            # -1.23 and -2.30 / -4.18 against -8.49 / -22.99 and -24.65 / -27.78 (finding 28).
            # Not the averaged actor: mixed on the same runs (best -2.05 and -0.84, last -2.05
            # and -4.62; finding 30). And three restarts, the one deployed chosen on validation
            # starts of seed 7, as for the random features: on own seeds 3-6 (eval seed 7,
            # validation seed 8, 40k) one run deploys -1.71 / -4.53, the best of three on
            # validation starts -1.06 / -3.05 (simulated over the four seeds' triples; the rule
            # set before the protocol run, finding 53); on the protocol -0.941 / -2.481 against
            # one run's -1.420 / -2.481 the same day (at sigma 1 restart 0 won on every seed;
            # finding 54)
            "nystrom": dict(
                _DRONE_RFF,
                landmark_low=NEAR_OBSERVATION_BOX[0],
                landmark_high=NEAR_OBSERVATION_BOX[1],
                **_BEST_OF_THREE,
            ),
            # and at sigma 1 the reflection symmetry, as the random features have it: on own
            # seeds 3-6 (eval seed 7, validation seed 8, 40k, one run each, the same day) one
            # run deploys -2.49 against -4.69 without it, the best of three on validation starts
            # -2.06 against -4.04 (simulated; the rule set before the runs reported); on the
            # protocol, with the three restarts, -1.889 against -2.481 (finding 56; restart 0
            # alone -2.78: the restarts' spread carried it); sigma 0 was not measured with it
            ("nystrom", 1.0): {"symmetry": True},
            # the MLP critic: termination with a price on failure. Unpriced, a failure ends the
            # costs and spinning over is the training problem's optimum (finding 16); priced at
            # -100 the validation starts (--eval-seed 7) give -7.4 and -25.1 at 40k steps (seeds
            # 1, 2), against -409 (seed 1) with the defaults; -1 leaves failing the better plan
            # from the states the runs visit, -1625 is too large to learn
            "mlp": {"terminate": True, "failure_reward": -100.0},
        },
    },
    "npg": {
        "pendulum": {"*": {}},
    },
    # DKUC (benchmarks/RESULTS.md, "DKUC: deep Koopman + MPC"; 15k steps, validation starts
    # --eval-seed 7). The drone needs a longer MPC horizon (60 steps = 0.48 s; 30 steps: -945,
    # seed 0). The pendulum needs a model that is right near the top, where the data are few
    # and the action's effect on (cos, sin) has the opposite sign to the bottom's: windows
    # weighted towards the goal and short episodes (more starts) give -1237 / -584 / -1043
    # (seeds 0-2) against -1474 / -1473 / -1478 with the defaults
    # The cart-pole stays at one run: three restarts chosen on validation starts do better on
    # own seeds (-737.9 / -724.5 against -752.5 / -747.8 at sigma 1 / 0) and on the protocol
    # at sigma 0 (-772.0 against -813.5; at sigma 1 restart 0 wins on every seed, -781.9),
    # but spend 45k steps where SDEC gets 15k on this system, over the budget the comparison
    # allows (issue 16); `--restarts 3 --validation-seed 7` trains them (finding 61)
    "dkuc": {
        "pendulum": {"*": {"reset_probability": 0.1, "goal_weighting": 10.0}},
        "quadrotor2d": {"*": {"mpc_horizon": 60}},
    },
}


def recipe(
    algo: str, system: str, features: str | None = None, sigma: float | None = None
) -> dict[str, Any]:
    """The recipe settings of ``system`` for ``algo``, the feature kind and the noise level
    (``{}`` if none): ``"*"``, then ``("*", sigma)``, the kind's, then ``(kind, sigma)``.

    Examples:
        >>> from sdec_trl.training.recipes import recipe
        >>> recipe("sac", "cartpole", "rff", sigma=0.0)["actor_horizon"]
        50
        >>> "actor_horizon" in recipe("sac", "cartpole", "mlp", sigma=0.0)
        False
    """
    table = RECIPES.get(algo, {}).get(system, {})
    kinds = ["*"] if features is None else ["*", features]
    out: dict[str, Any] = {}
    for kind in kinds:
        out.update(table.get(kind, {}))
        if sigma is not None:
            out.update(table.get((kind, float(sigma)), {}))
    return out


def make_config(algo: str = "sac", **settings) -> TrainConfig:
    """A config of ``algo``: the defaults, the system's recipe, then ``settings``.

    Args:
        algo: ``"sac"`` or ``"npg"``.
        **settings: config fields (``system``, ``features``, ``sigma``, ...); they override the
            recipe.

    Examples:
        >>> from sdec_trl.training.recipes import make_config
        >>> make_config("sac", system="pendulum", sigma=1.0).num_features  # the recipe's
        2048
        >>> make_config("sac", system="pendulum", num_features=64).num_features
        64
        >>> make_config("sac", system="pendulum", features="nystrom").num_features  # defaults
        512
    """
    cls = get_algorithm(algo).config_class
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(settings) - set(fields))
    if unknown:
        raise ValueError(f"unknown setting(s) {unknown} for --algo {algo}.")
    system = settings.get("system", fields["system"].default)
    features = settings.get(
        "features", fields["features"].default if "features" in fields else None
    )
    sigma = settings.get("sigma", fields["sigma"].default)
    merged = {**recipe(algo, system, features, sigma), **settings}
    return cls(**merged)


def recipes_help() -> str:
    """The recipe table as text (for ``sdec-trl train --help``)."""
    lines = ["per-system recipes (applied before any flag; see benchmarks/RESULTS.md):"]
    for algo, systems in RECIPES.items():
        for system, kinds in systems.items():
            for kind, values in kinds.items():
                shown = ", ".join(f"{k}={v}" for k, v in values.items()) or "(the defaults)"
                if isinstance(kind, tuple):  # (kind, sigma): that noise level only
                    kind = f"{kind[0]} at sigma={kind[1]:g}"
                lines.append(f"  {algo} {system} {kind}: {shown}")
    return "\n".join(lines)
