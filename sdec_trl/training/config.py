"""Plain dataclass configurations: the CLI fills them, the run folder stores them as JSON."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from sdec_trl.checks import (
    check_int,
    check_nonnegative,
    check_positive,
    check_positive_sequence,
    check_real,
)
from sdec_trl.systems import SYSTEMS
from sdec_trl.systems.quadrotor2d import FAILURE_REGIONS

__all__ = [
    "FEATURES",
    "CollectionRounds",
    "DKUCConfig",
    "FeatureConfig",
    "NPGConfig",
    "SACConfig",
    "TrainConfig",
    "config_from_dict",
    "field_docs",
    "load_config",
    "parse_assignment",
    "parse_assignments",
    "parse_value",
]

#: Critic / feature kinds: the two spectral truncations and the MLP baseline.
FEATURES = ("rff", "nystrom", "mlp")


@dataclass
class TrainConfig:
    """What every training algorithm of the library shares.

    Attributes:
        system: a built-in system name (``pendulum``, ``pendubot``, ``cartpole``,
            ``quadrotor2d``), a user's system as ``"package.module:attribute"`` (a
            ControlSystem, or a factory called with ``sigma=``), or the ``name`` of a user's
            ControlSystem given to the trainer.
        sigma: the noise level (``std = sigma * dt`` on the system's noisy coordinates).
        seed: the seed of everything random in the run (torch, environments, features).
        total_steps: environment steps (frames) to train for, over all parallel envs.
        num_envs: parallel environments of the batched training env.
        eval_every: frames between two evaluations (the protocol of docs/systems.md).
        eval_episodes: episodes per evaluation (50 in the protocol).
        eval_seed: seed of the evaluation starts and noise; the protocol's fixed seed by
            default. Tune settings with another one (validation starts), then report on the
            protocol's.
        validation_seed: seed of validation starts (None: no validation). When set, every
            evaluation also runs the policy on these starts (``eval_episodes`` of them) and the
            checkpoint with the best validation return so far is kept as ``best.pt`` beside
            the latest one: the policy a user deploys is chosen on starts of its own, never
            on the protocol's, which then reports it without bias. It must differ from
            ``eval_seed``. SAC's evaluations swing between checkpoints (a pendubot seed at -9.0
            after 12.6k steps and -141 after 30k: benchmarks/RESULTS.md, finding 18).
        restarts: independent runs of this configuration (``1``: one run), restart ``j`` with
            the seed :func:`~sdec_trl.training.restarts.restart_seed` ``(seed, j)`` (restart 0
            is the run of ``seed`` itself: its network, features and episodes), each trained
            for ``total_steps`` in the folder's ``restart_j/``; the policy deployed is the
            checkpoint with the best validation return over all of them, so ``restarts > 1``
            needs ``validation_seed``. The environment steps spent are ``restarts *
            total_steps``. On the drone the outcome of one run depends on its random-feature
            draw as much as on the rest of its seed (a seed stuck at -4.0 scores -0.32 with
            another draw: benchmarks/RESULTS.md, finding 51); restarts chosen on validation
            starts take some of that variance out of the deployed policy.
        checkpoint_every: frames between two checkpoints (0: at every evaluation only).
        terminate: use the system's optional training-time failure termination.
        failure_reward: with ``terminate``, the reward of a failed step, which ends the episode
            (None: the step's own reward). The pendubot's and the drone's rewards are costs, so
            without it a failure ends the costs and is the best outcome the training problem
            has: its optimum is to fail fast (benchmarks/RESULTS.md, finding 16).
        training_cost: the drone's training reward also pays this many times its regularising
            cost (velocities, attitude, rate and thrust about the hover; 0: none). Its reward
            has no curvature in the action, so near the hover no fitted critic ranks the
            actions without it (finding 17). Training only; the evaluation keeps the reward.
        failure_region: with ``terminate``, the drone's failure region: ``"authors"`` or
            ``"near"`` (0.5 m, 45 degrees or 10 rad/s from the hover; see
            :func:`~sdec_trl.systems.quadrotor2d.make_quadrotor2d`).
        threads: torch intra-op threads (None: the cores idle when training starts, at most
            torch's default; see :func:`~sdec_trl.training.trainer.resolve_threads`).
        device: torch device of the run.
    """

    algo: ClassVar[str] = "base"
    #: Fields that may change when a run is resumed (the rest must match the checkpoint).
    resumable_changes: ClassVar[frozenset] = frozenset(
        {"total_steps", "eval_every", "checkpoint_every", "threads", "restarts"}
    )

    system: str = "pendulum"
    sigma: float = 0.0
    seed: int = 0
    total_steps: int = 30_000
    num_envs: int = 8
    eval_every: int = 2_500
    eval_episodes: int = 50
    eval_seed: int = 20_231_124
    validation_seed: int | None = None
    restarts: int = 1
    checkpoint_every: int = 0
    terminate: bool = False
    failure_reward: float | None = None
    training_cost: float = 0.0
    failure_region: str = "authors"
    threads: int | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in _bool_fields(type(self)):  # a flag given as "True"/"False" is truthy
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be True or False, got {value!r}.")
        if not isinstance(self.system, str) or not self.system:
            raise ValueError(f"system must be a non-empty name, got {self.system!r}.")
        check_int("seed", self.seed, 0)
        check_int("eval_seed", self.eval_seed, 0)
        check_int("validation_seed", self.validation_seed, 0, optional=True)
        if self.validation_seed is not None and self.validation_seed == self.eval_seed:
            raise ValueError(
                f"validation_seed must differ from eval_seed ({self.eval_seed}): a policy chosen "
                "on the starts that then report it is tuned to its test set."
            )
        for name in ("total_steps", "num_envs", "eval_every", "eval_episodes", "restarts"):
            check_int(name, getattr(self, name))
        if self.restarts > 1 and self.validation_seed is None:
            raise ValueError(
                f"restarts={self.restarts} needs validation_seed: the policy deployed is the "
                "restart with the best return on the validation starts (e.g. validation_seed=7, "
                "--validation-seed 7)."
            )
        check_int("checkpoint_every", self.checkpoint_every, 0)
        check_int("threads", self.threads, optional=True)
        if self.terminate and self.system in ("pendulum", "cartpole"):
            raise ValueError(
                f"terminate=True is the optional training termination of pendubot and "
                f"quadrotor2d; {self.system!r} has none (the cart-pole always terminates)."
            )
        if self.failure_reward is not None:
            if not self.terminate:
                raise ValueError(
                    f"failure_reward={self.failure_reward!r} needs terminate=True (it is the "
                    "reward of the step that ends a training episode by failure)."
                )
            if not math.isfinite(float(self.failure_reward)):
                raise ValueError(
                    f"failure_reward must be a finite float, got {self.failure_reward!r}."
                )

        drone_only = {"training_cost": 0.0, "failure_region": "authors"}
        # a built-in system other than the drone (a user's factory may take them)
        other = self.system in SYSTEMS and self.system != "quadrotor2d"
        for name, default in drone_only.items():
            if getattr(self, name) != default and other:
                raise ValueError(
                    f"{name}={getattr(self, name)!r} is an option of quadrotor2d; "
                    f"{self.system!r} has none."
                )
        cost = self.training_cost
        if not (isinstance(cost, int | float) and math.isfinite(cost) and cost >= 0.0):
            raise ValueError(f"training_cost must be a finite float >= 0, got {cost!r}.")
        if self.failure_region not in FAILURE_REGIONS:
            raise ValueError(
                f"failure_region must be one of {list(FAILURE_REGIONS)}, got "
                f"{self.failure_region!r}."
            )
        if self.failure_region != "authors" and not self.terminate:
            raise ValueError(
                f"failure_region={self.failure_region!r} needs terminate=True (it is where a "
                "training episode ends by failure)."
            )

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["algo"] = self.algo
        return out

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    def differences(self, other: TrainConfig) -> dict[str, tuple[Any, Any]]:
        """Fields (outside :attr:`resumable_changes`) where ``other`` differs from ``self``."""
        mine, theirs = self.to_dict(), other.to_dict()
        return {
            k: (mine.get(k), theirs.get(k))
            for k in sorted(set(mine) | set(theirs))
            if k not in self.resumable_changes and mine.get(k) != theirs.get(k)
        }


@dataclass
class FeatureConfig:
    """The spectral-feature settings SAC and Algorithm 1 share (a mixin of their configs).

    Attributes:
        features: the critic's features: ``rff`` (random Fourier), ``nystrom``, or (SAC only)
            ``mlp``, the SAC baseline's MLP critic.
        num_features: spectral features ``m`` (per critic head with ``independent_heads``).
        num_landmarks: Nystrom landmarks (``None``: as many as features, the authors' choice).
        bandwidth: the kernel bandwidth (the noise scale of the paper's lemmas).
        bandwidth_scales: per-coordinate multipliers of the bandwidth, one per coordinate of
            ``obs(f(s, a))`` (``None``: one bandwidth for all).
        kernel_alpha: the factorisation scale ``alpha`` of the features, in ``[0, 1)``.
        landmark_low: lower corner of the box Nystrom landmarks are drawn from, one number per
            coordinate of ``obs(f(s, a))`` (``None``: the system's observation box; a user's
            system without one needs it).
        landmark_high: upper corner of that box (given together with ``landmark_low``).
    """

    #: The feature kinds the algorithm accepts.
    feature_kinds: ClassVar[tuple[str, ...]] = ("rff", "nystrom")

    features: str = "rff"
    num_features: int = 512
    num_landmarks: int | None = None
    bandwidth: float = 1.0
    bandwidth_scales: tuple[float, ...] | None = None
    kernel_alpha: float = 0.0
    landmark_low: tuple[float, ...] | None = None
    landmark_high: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.features not in self.feature_kinds:
            raise ValueError(
                f"unknown features {self.features!r} for {self.algo}; expected one of "
                f"{list(self.feature_kinds)}."
            )
        # num_features, num_landmarks and bandwidth are checked by the feature transforms when
        # the trainer builds them (before anything is written to the run folder);
        # kernel_alpha and bandwidth_scales are this config's words for the transforms'
        # alpha and coordinate_scale, checked here so the message names the setting
        if self.bandwidth_scales is not None:
            self.bandwidth_scales = check_positive_sequence(
                "bandwidth_scales",
                self.bandwidth_scales,
                what=", one per coordinate of obs(f(s, a))",
            )
        check_real("kernel_alpha", self.kernel_alpha, low=0.0, high=1.0, high_open=True)
        if (self.landmark_low is None) != (self.landmark_high is None):
            raise ValueError("landmark_low and landmark_high must be given together.")
        if self.landmark_low is not None:
            _check_box_corners(self, "landmark_low", "landmark_high", strict=True)

    @property
    def landmark_box(self) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """``(landmark_low, landmark_high)`` or ``None``."""
        if self.landmark_low is None:
            return None
        return self.landmark_low, self.landmark_high


class CollectionRounds:
    """Collection in rounds (a mixin of the off-policy configs, which have ``num_envs``,
    ``steps_per_round`` and ``warmup_steps``): ``num_envs * steps_per_round`` frames, then a
    round of updates."""

    @property
    def frames_per_round(self) -> int:
        """Frames collected between two rounds of updates (``num_envs * steps_per_round``)."""
        return self.num_envs * self.steps_per_round

    @property
    def warmup_frames(self) -> int:
        """``warmup_steps`` rounded up to whole collection rounds (what actually runs)."""
        return -(-self.warmup_steps // self.frames_per_round) * self.frames_per_round


@dataclass
class SACConfig(FeatureConfig, CollectionRounds, TrainConfig):
    """SDEC-SAC (the paper's practical SDEC) and its MLP-critic baseline.

    Defaults follow the authors' settings (actor MLP 2x256 with log-std in [-5, 2], Adam 3e-4
    for the critic and the temperature, initial temperature 0.1 learned with target entropy
    ``-action_dim``, Polyak ``tau = 0.005``, two critic heads, bandwidth 1, the features
    normalised by a LayerNorm with a learnable gain and scaled by 10) except where this
    library measured better: a ReLU actor, an actor learning rate of 1e-4, batch 256, a
    1000-step warm-up, a target update every step, and the whole update compiled as one graph
    (benchmarks/RESULTS.md, "SDEC-SAC defaults: why each differs from the authors'", has the
    runs behind each choice). The
    feature settings are those of :class:`FeatureConfig`.

    Attributes:
        reward_scale: training-time reward multiplier ``c``: the environment's rewards and
            the critic's ``Q = c r + gamma (...)`` (the evaluation never scales).
        normalize: the authors' LayerNorm normalisation of the features.
        feature_scale: fixed multiplier of the (normalised) features.
        num_critics: heads of the clipped double-Q ensemble.
        independent_heads: give each head its own ``num_features`` random features (an
            independent draw; ``num_critics`` times the feature cost) instead of sharing one
            set, on which the heads' least-squares fits coincide and the double-Q minimum
            checks no over-estimation. Random features only.
        critic_ridge: ridge ``lambda`` on the spectral critic's head weights, added to the
            critic loss (:class:`~sdec_trl.losses.SpectralSACLoss`); 0 = none. Not for the MLP.
        critic_fit: how the spectral critic's heads learn: ``"sgd"`` (Adam on the soft
            Bellman loss over replay minibatches, SAC's) or ``"lstsq"``: after every round of
            updates each head is set to the ridge least-squares fit of the soft Bellman
            targets (:meth:`~sdec_trl.losses.SpectralSACLoss.fit_critic`, LSPE's regression
            step of Algorithm 1) on ``critic_fit_samples`` draws from the last
            ``critic_window`` frames, i.e. an evaluation of the current policy on its own
            recent data; the actor and the temperature still take SAC's gradient steps. On
            the linear-quadratic check of issue 11 (item 4) it makes the policy as precise as
            LQR near the goal, where SGD leaves an offset; from the start of a swing-up, whose
            values span hundreds, recent data do not cover the value and it fails (the
            pendulum, the pendubot, the drone: benchmarks/RESULTS.md, findings 20 and 21).
            Spectral critics only.
        critic_fit_after: ``"lstsq"``: frames of the SGD critic before the least-squares fit
            takes over (0: from the start): SGD learns the task's whole value, then the fit
            evaluates the policy where it goes. The pendubot's recipe (20,000; finding 21).
        critic_window: ``"lstsq"``: the fit's data, the latest frames.
        critic_fit_samples: ``"lstsq"``: draws (with replacement) from the window per fit.
        critic_fit_ridge: ``"lstsq"``: the ridge ``lambda`` on the head weights over the
            (normalised, scaled) features of the mean-squared regression.
        critic_fit_anchor: ``"lstsq"``: what the ridge pulls the heads toward: ``"zero"``
            (plain ridge) or ``"heads"``, the weights the fit replaces (a proximal step;
            :func:`~sdec_trl.losses.centred_ridge_fit`): the directions the window does not
            determine keep what the critic had.
        value_prior: add the discounted LQR cost-to-go about the system's goal, ``V_0(f(s, a))``,
            to the spectral critic beside the reward (:func:`~sdec_trl.baselines.lqr_value_prior`
            with the LQR controller's weights; :mod:`sdec_trl.modules.value_prior`), so the
            features fit ``V - V_0``: the value's quadratic part near the goal is then exact
            (benchmarks/RESULTS.md, issue 11, findings 22 and 23). Needs a target equilibrium.
        value_prior_floor: with ``value_prior``, clip ``V_0`` below at this negative value (in
            the system's reward units): the quadratic where the linearisation holds, flat
            beyond (``None``: no clip).
        training_cost_final: anneal the drone's ``training_cost`` ``c`` to this value (in
            ``(0, training_cost]``; ``None``: constant): ``c`` falls geometrically from
            ``training_cost`` to ``training_cost_final`` between the fractions
            ``training_cost_anneal`` of ``total_steps``. The cost makes the hover learnable
            (finding 17) and biases its optimum (the LQR of ``c = 300`` scores -2.26 on the
            drone's own reward at sigma 1, of ``c = 100`` -1.80, finding 25): learnt at a large
            ``c``, the policy is meant to follow a smaller one (on the drone it does not yet:
            every annealed run did worse, finding 29; no recipe uses it). Every sampled
            minibatch's rewards are recomputed at the current ``c`` (the replay buffer holds
            frames of every ``c``), and a ``value_prior`` follows ``c`` (the LQR of the current
            cost). Needs ``n_steps = 1`` and a built-in system (the training reward is rebuilt
            by name).
        training_cost_anneal: ``(start, end)``, fractions of ``total_steps`` with ``0 <= start
            < end <= 1``: ``c`` is ``training_cost`` until ``start``, ``training_cost_final``
            from ``end`` on.
        value_cap: clip the target critic's next-state value at the largest discounted return
            the rewards allow, ``reward_scale * reward_max / (1 - gamma)`` (``reward_scale *
            reward_max`` for a negative bound where episodes can end; 0 for the built-in
            systems, whose rewards are costs), so an over-estimating critic cannot raise its own
            targets above what any policy can earn. Needs the system's ``reward_max``.
        critic_hidden: hidden widths of the MLP critic (``features = "mlp"``).
        actor_hidden, actor_activation: the actor MLP.
        actor_lr, critic_lr, alpha_lr: Adam learning rates.
        lr_decay: the learning rates' factor at the end of training: each of ``actor_lr``,
            ``critic_lr`` and ``alpha_lr`` falls from its value to ``lr_decay`` times it along
            a half cosine over the run's ``total_steps`` frames,
            ``lr_t = lr (d + (1 - d) (1 + cos(pi t / T)) / 2)``; 1 keeps them constant (SAC's).
            A decay to 0.1 does not stop the drone's late wander, but at 40k steps it makes it
            smaller; the drone's random-feature recipe uses it (benchmarks/RESULTS.md,
            findings 19 and 26).
        actor_average: Polyak-Ruppert averaging of the actor's iterates: ``0`` evaluates and
            deploys the actor itself; ``tau`` in ``(0, 1)`` keeps an exponential moving average
            of its weights, ``theta_bar <- theta_bar + (1 - (1 - tau)^n) (theta - theta_bar)``
            after each round of ``n`` updates (a time constant of about ``1 / tau`` updates),
            and the evaluations, ``best.pt`` and ``sdec-trl eval`` use the average; the data
            are still collected by the actor, which is evaluated beside the average on the
            same starts (``eval/actor_return_mean``). Meant for policies that wander between
            checkpoints; the drone's random-feature recipe uses it (benchmarks/RESULTS.md,
            finding 30).
        start_probability: the share of training episodes that start from a state drawn
            uniformly from the box ``[start_low, start_high]`` (state coordinates) instead of
            the system's initial distribution (:class:`~sdec_trl.envs.ExploringStarts`); 0, the
            default, starts them all from the system's own states. Evaluations always do. Meant
            for goals the behaviour policy never reaches on its own (the cart-pole's caught
            pole), which the critic must see to learn that they are worth reaching.
        start_low, start_high: the corners of that box (``state_dim`` numbers each, needed
            with ``start_probability > 0``).
        symmetry: build the system's reflection symmetry
            (:class:`~sdec_trl.systems.Reflection`, ``f(R s, G a) = R f(s, a)``, ``r(R s, G a)
            = r(s, a)``; every built-in has one) into the learner: the critic on the averaged
            features ``psi(z) + psi(D z)`` (:class:`~sdec_trl.transforms.SymmetrizedFeatures`,
            so ``Q(R s, G a) = Q(s, a)`` exactly; ``V*`` is invariant, so nothing it needs is
            lost) and an equivariant actor (:class:`~sdec_trl.modules.ReflectionEquivariant`,
            whose action at a goal the reflection fixes is the goal's). Both evaluate their
            network twice per input (an update about 1.2-1.4 times slower). Spectral critics only;
            the random-feature recipes of the pendubot and the drone use it (benchmarks/RESULTS.md,
            findings 36 and 40).
        landmark_source: where the Nystrom landmarks come from: ``"box"`` (the default, the
            authors' choice: uniform in ``landmark_low`` / ``landmark_high`` or the system's
            observation box, drawn before training) or ``"warmup"``: at the end of the warm-up,
            before the first update, ``num_landmarks`` of the warm-up frames' points
            ``obs(f(s, a))`` drawn without replacement (the data's own distribution as the
            paper's ``mu_nys``; :meth:`~sdec_trl.transforms.NystromFeatures.set_landmarks`).
            The box's landmarks cover the visited states poorly where the observation box is
            large and mostly unvisited, or where observations lie on a curve (an angle's cos and
            sin on the circle): on the cart-pole 47 % of the kernel at visited points against
            82-88 % from its warm-up frames (benchmarks/RESULTS.md, finding 63). Needs
            ``features="nystrom"``, no landmark box and at least ``num_landmarks`` warm-up
            frames.
        actor_horizon: ``H``: the actor's loss runs the policy ``H - 1`` steps through the
            system's known model (its dynamics, noise, reward and failures) before the critic,
            ``sum_t gamma^t (alpha log pi - c r) + gamma^(H-1) (alpha log pi - Q)``, and
            differentiates it through ``f`` to every action (a stochastic value gradient, the
            SAC-SVG(H) of Amos et al. 2021; :class:`~sdec_trl.losses.SpectralSACLoss`); 1 is
            SAC's ``alpha log pi - Q``. The critic and its targets are unchanged. Each update
            costs about ``H`` actor and model passes more, and the compiled update's graph
            grows with ``H``. Spectral critics only (benchmarks/RESULTS.md, issue 11, finding
            37).
        alpha_init: initial temperature.
        target_entropy: the entropy the temperature's loss holds the policy at; ``None`` is
            ``-action_dim`` (the authors'). Lower makes the policy whose soft ``Q`` the critic
            learns nearer the deterministic policy that is evaluated.
        tau: Polyak coefficient of the target critic.
        target_update_every: updates between two target updates.
        n_steps: the critic's target is the n-step return (TorchRL's ``MultiStep`` on each
            collected round: the discounted rewards of up to ``n`` steps, then the target
            critic); 1 is the one-step target of SAC. The bootstrapped error of the target is
            discounted by ``gamma ** n`` instead of ``gamma``; the return is that of the
            policies that collected the data (no off-policy correction).
        batch_size: minibatch size.
        buffer_size: replay capacity (frames).
        warmup_steps: frames of uniformly random actions before learning starts (rounded up to
            whole collection rounds of ``num_envs * steps_per_round`` frames).
        steps_per_round: env steps per env between two rounds of updates. With many envs
            (cheaper per frame), lower it to keep ``num_envs * steps_per_round`` near the
            default's 200 frames: the learning curve per update then stays the same
            (64 x 3 and 200 x 1 measured, benchmarks/RESULTS.md, "Collection").
        updates_per_step: gradient updates per collected frame (the update-to-data ratio).
        compile: run each update (loss, gradients, Adam, the Polyak update) as one graph
            compiled with ``torch.compile``, after a one-off compilation at the first update
            (on a 2-core box 25-36 s with an empty compile cache, 7-9 s from the cache every
            later run on the machine reads; benchmarks/first_compile.py); falls back to eager
            execution, with a warning, where compilation fails. Eagerly an update is 4-5 times
            slower (the pendulum's recipe), so compiling pays for itself after about 200
            updates from a warm cache and 800 from an empty one.
    """

    algo: ClassVar[str] = "sac"

    feature_kinds: ClassVar[tuple[str, ...]] = FEATURES

    total_steps: int = 15_000
    reward_scale: float = 1.0
    normalize: bool = True
    feature_scale: float = 10.0
    num_critics: int = 2
    independent_heads: bool = False
    critic_ridge: float = 0.0
    critic_fit: str = "sgd"
    critic_fit_after: int = 0
    critic_window: int = 5_000
    critic_fit_samples: int = 8_192
    critic_fit_ridge: float = 0.003
    critic_fit_anchor: str = "zero"
    value_prior: bool = False
    value_prior_floor: float | None = None
    training_cost_final: float | None = None
    training_cost_anneal: tuple[float, float] = (0.25, 0.75)
    value_cap: bool = False
    critic_hidden: tuple[int, ...] = (256, 256)
    actor_hidden: tuple[int, ...] = (256, 256)
    actor_activation: str = "relu"
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    lr_decay: float = 1.0
    actor_average: float = 0.0
    start_probability: float = 0.0
    start_low: tuple[float, ...] | None = None
    start_high: tuple[float, ...] | None = None
    symmetry: bool = False
    landmark_source: str = "box"
    actor_horizon: int = 1
    alpha_init: float = 0.1
    target_entropy: float | None = None
    tau: float = 0.005
    target_update_every: int = 1
    n_steps: int = 1
    batch_size: int = 256
    buffer_size: int = 1_000_000
    warmup_steps: int = 1_000
    steps_per_round: int = 25
    updates_per_step: float = 1.0
    compile: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("critic_hidden", "actor_hidden"):
            setattr(self, name, _layer_widths(name, getattr(self, name)))
        if self.independent_heads and self.features != "rff":
            raise ValueError(
                "independent_heads needs features='rff' (independent draws per head); Nystrom "
                f"features of one Gram matrix are not independent, got {self.features!r}."
            )
        self._check_landmark_source()
        check_nonnegative("critic_ridge", self.critic_ridge)
        if self.value_prior_floor is not None:
            if not self.value_prior:
                raise ValueError(
                    f"value_prior_floor={self.value_prior_floor!r} clips the value prior: it "
                    "needs value_prior=True."
                )
            check_real("value_prior_floor", self.value_prior_floor, high=0.0, high_open=True)
        self._check_cost_anneal()
        if self.value_prior and self.features == "mlp":
            raise ValueError(
                "value_prior adds a known value beside the spectral critic's linear heads; the "
                "MLP critic (features='mlp') has none: use value_prior=False."
            )
        if self.critic_ridge and self.features == "mlp":
            raise ValueError(
                "critic_ridge is a ridge on the spectral critic's linear heads; the MLP critic "
                f"has none (features='mlp'), got critic_ridge={self.critic_ridge}."
            )
        if self.symmetry and self.features == "mlp":
            raise ValueError(
                "symmetry averages the spectral critic's features over the system's reflection; "
                "the MLP critic (features='mlp') has none: use symmetry=False."
            )
        check_int("actor_horizon", self.actor_horizon)
        if self.actor_horizon > 1 and self.features == "mlp":
            raise ValueError(
                f"actor_horizon={self.actor_horizon} rolls the actor through the system's model "
                "before the spectral critic; the MLP critic (features='mlp', the model-free "
                "baseline) takes actor_horizon=1."
            )
        if self.critic_fit not in ("sgd", "lstsq"):
            raise ValueError(f"critic_fit must be 'sgd' or 'lstsq', got {self.critic_fit!r}.")
        if self.critic_fit == "lstsq" and self.features == "mlp":
            raise ValueError(
                "critic_fit='lstsq' solves the spectral critic's linear heads; the MLP critic "
                "(features='mlp') has none: use critic_fit='sgd'."
            )
        check_nonnegative("critic_fit_ridge", self.critic_fit_ridge)
        if self.critic_fit_anchor not in ("zero", "heads"):
            raise ValueError(
                f"critic_fit_anchor must be 'zero' or 'heads', got {self.critic_fit_anchor!r}."
            )
        check_int("critic_fit_after", self.critic_fit_after, 0)
        for name in (
            "critic_window",
            "critic_fit_samples",
            "num_critics",
            "target_update_every",
            "n_steps",
            "batch_size",
            "buffer_size",
            "steps_per_round",
        ):
            check_int(name, getattr(self, name))
        for name in (
            "reward_scale",
            "feature_scale",
            "actor_lr",
            "critic_lr",
            "alpha_lr",
            "alpha_init",
            "updates_per_step",
        ):
            check_positive(name, getattr(self, name))
        check_real("tau", self.tau, low=0.0, high=1.0, low_open=True)
        check_real("lr_decay", self.lr_decay, low=0.0, high=1.0, low_open=True)
        check_real("actor_average", self.actor_average, low=0.0, high=1.0, high_open=True)
        self._check_start_box()
        if self.target_entropy is not None:
            check_real("target_entropy", self.target_entropy)
        check_int("warmup_steps", self.warmup_steps, 0)
        self._check_some_update_runs()

    def _check_landmark_source(self) -> None:
        if self.landmark_source not in ("box", "warmup"):
            raise ValueError(
                f"landmark_source must be 'box' or 'warmup', got {self.landmark_source!r}."
            )
        if self.landmark_source != "warmup":
            return
        if self.features != "nystrom":
            raise ValueError(
                "landmark_source='warmup' draws Nystrom landmarks from the warm-up frames: it "
                f"needs features='nystrom', got {self.features!r}."
            )
        if self.landmark_low is not None:
            raise ValueError(
                "landmark_source='warmup' draws the landmarks from the warm-up frames; "
                "landmark_low / landmark_high give a box to draw them from: give one or the other."
            )
        needed = self.num_landmarks or self.num_features
        if self.warmup_frames < needed:
            raise ValueError(
                f"landmark_source='warmup' draws {needed} landmarks (num_landmarks) from the "
                f"warm-up frames, but the warm-up has {self.warmup_frames} (warmup_steps "
                f"{self.warmup_steps} rounded up to whole rounds): raise warmup_steps to at "
                f"least {needed} or lower num_landmarks."
            )

    def _check_start_box(self) -> None:
        check_real("start_probability", self.start_probability, low=0.0, high=1.0)
        given = (self.start_low is not None, self.start_high is not None)
        if self.start_probability > 0 and not all(given):
            raise ValueError(
                f"start_probability={self.start_probability} draws training starts from the box "
                "[start_low, start_high]: give both corners (state_dim numbers each)."
            )
        if any(given) and not self.start_probability > 0:
            raise ValueError(
                "start_low / start_high are the box of start_probability's exploring starts: "
                "give start_probability > 0 with them, or leave them out."
            )
        if all(given):
            _check_box_corners(self, "start_low", "start_high", strict=False)

    def _check_cost_anneal(self) -> None:
        anneal = self.training_cost_anneal
        if not (
            isinstance(anneal, tuple | list)
            and len(anneal) == 2
            and all(isinstance(x, int | float) and math.isfinite(x) for x in anneal)
            and 0.0 <= anneal[0] < anneal[1] <= 1.0
        ):
            raise ValueError(
                "training_cost_anneal must be two fractions (start, end) of total_steps with "
                f"0 <= start < end <= 1, got {anneal!r}."
            )
        self.training_cost_anneal = (float(anneal[0]), float(anneal[1]))
        final = self.training_cost_final
        if final is None:
            return
        if not self.training_cost:
            raise ValueError(
                f"training_cost_final={final!r} anneals the training cost: it needs "
                "training_cost > 0 (the cost it starts from)."
            )
        check_real("training_cost_final", final, low=0.0, high=self.training_cost, low_open=True)
        if self.n_steps != 1:
            raise ValueError(
                f"training_cost_final recomputes each sampled step's reward at the current cost; "
                f"the n-step sums of n_steps={self.n_steps} cannot be: use n_steps=1."
            )

    def training_cost_at(self, frames: int) -> float:
        """The training cost ``c`` after ``frames``: ``training_cost`` without an anneal,
        else geometric from ``training_cost`` to ``training_cost_final`` between the fractions
        ``training_cost_anneal`` of ``total_steps``.

        Examples:
            >>> from sdec_trl.training import SACConfig
            >>> cfg = SACConfig(system="quadrotor2d", total_steps=1000, warmup_steps=0,
            ...                 training_cost=300.0, training_cost_final=30.0,
            ...                 training_cost_anneal=(0.2, 0.6))
            >>> [round(cfg.training_cost_at(t), 1) for t in (0, 200, 400, 600, 900)]
            [300.0, 300.0, 94.9, 30.0, 30.0]
        """
        c0, c1 = self.training_cost, self.training_cost_final
        if c1 is None:
            return c0
        start, end = (f * self.total_steps for f in self.training_cost_anneal)
        progress = min(max((frames - start) / (end - start), 0.0), 1.0)
        return c0 * (c1 / c0) ** progress

    def _check_some_update_runs(self) -> None:
        """Refuses settings under which training would end without one gradient update."""
        if self.buffer_size < self.batch_size:
            raise ValueError(
                f"buffer_size ({self.buffer_size}) must be >= batch_size ({self.batch_size}): "
                "a minibatch is drawn from the replay buffer."
            )
        per_round, warmup = self.frames_per_round, self.warmup_frames
        rounds = -(-self.total_steps // per_round)
        # the first round with updates: after the warm-up, with batch_size frames stored
        first = max(warmup // per_round + 1, -(-self.batch_size // per_round))
        updates = math.floor(self.updates_per_step * per_round * (rounds - first + 1) + 1e-9)
        if rounds < first or updates < 1:
            need = first * per_round if rounds < first else None
            hint = (
                f"raise total_steps to at least {need} or lower warmup_steps"
                if need is not None
                else "raise updates_per_step or total_steps"
            )
            raise ValueError(
                f"total_steps={self.total_steps} would end before the first gradient update "
                f"(updates start after the warm-up of {warmup} frames, warmup_steps rounded up "
                f"to whole rounds of num_envs * steps_per_round = {per_round} frames, once the "
                f"buffer holds batch_size={self.batch_size} frames): {hint}."
            )


@dataclass
class NPGConfig(FeatureConfig, TrainConfig):
    """Algorithm 1 (SDEC as the paper states it): LSPE policy evaluation + natural policy gradient.

    Every iteration collects fresh samples of the current log-linear policy with
    ``num_envs`` parallel environments (after ``burn_in`` steps per environment), evaluates it
    by ``lspe_iterations`` fixed-point iterations of least squares, and steps
    ``theta += step_size * w``.

    Attributes:
        action_resolution: grid points per action dimension of the candidate actions.
        step_size: the NPG step ``eta``.
        lspe_iterations: ``T`` of Algorithm 1.
        ridge: ridge of the least squares (on ``Phi^T Phi / n``).
        samples_per_iteration: ``n``, transitions per evaluation (rounded up to whole steps of
            all environments).
        burn_in: steps per environment discarded before each iteration's samples.
        occupancy: sample the discounted occupancy measure (reset with probability
            ``1 - gamma`` after each step) instead of the within-episode distribution.
        warm_start: start LSPE from the previous iteration's ``w`` (Algorithm 1: from 0).
    """

    algo: ClassVar[str] = "npg"

    num_envs: int = 100
    total_steps: int = 400_000
    eval_every: int = 20_000
    action_resolution: int = 21
    step_size: float = 0.05
    lspe_iterations: int = 300
    ridge: float = 1e-6
    samples_per_iteration: int = 20_000
    burn_in: int = 0
    occupancy: bool = False
    warm_start: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("lspe_iterations", "samples_per_iteration"):
            check_int(name, getattr(self, name))
        check_int("action_resolution", self.action_resolution, 2)
        check_int("burn_in", self.burn_in, 0)
        check_positive("step_size", self.step_size)
        check_nonnegative("ridge", self.ridge)


@dataclass
class DKUCConfig(CollectionRounds, TrainConfig):
    """Deep Koopman with control + MPC (the paper's DKUC baseline): a data-driven model.

    The lifted linear model ``z' = A z + B a + c``, ``z = [x, g_theta(x)]``
    (:class:`~sdec_trl.modules.KoopmanModel`) is trained on the environment's transitions by
    the multi-step prediction loss (:class:`~sdec_trl.losses.KoopmanLoss`) and controlled by
    box-constrained linear MPC (:class:`~sdec_trl.baselines.LinearMPC`) with a quadratic cost
    fitted to the reward; it never calls the system's dynamics. Data: ``warmup_steps`` of
    uniformly random actions, then the MPC on the current model with Gaussian exploration.

    Attributes:
        lift_dim: learned observables ``p`` of the lifting (0: linear DMD with control).
        lift_hidden: hidden widths of the lifting network ``g_theta``.
        lift_activation: its activation (``elu``, ``relu``, ``tanh``).
        prediction_horizon: ``H``, the steps of each training window of the multi-step loss.
        lifted_weight: weight of the lifted-space term of the loss.
        goal_weighting: weight each training window by ``exp(-goal_weighting * c / mean c)``,
            ``c`` the MPC's cost at the window's first observation (0: all windows alike), so
            the model is most accurate near the goal, where the MPC needs it.
        model_lr: Adam learning rate of the model.
        batch_size: windows per gradient step.
        buffer_size: replay capacity (frames).
        warmup_steps: frames of uniformly random actions before the first model fit
            (rounded up to whole collection rounds).
        steps_per_round: env steps per env between two rounds of model updates.
        updates_per_step: model gradient steps per collected frame.
        exploration_std: std of the Gaussian noise added to the MPC's actions while
            collecting, as a fraction of the action box's half-width.
        reset_probability: while collecting, end each episode after every step with this
            probability (a truncation), so the data holds more starts of the reset
            distribution, e.g. more visits near the goal (0: whole episodes).
        mpc_horizon: the MPC's receding horizon.
        terminal_weight: multiplier of the state cost at the horizon's last step.
        qp_iterations: projected Newton iterations of each MPC plan.
        cost_obs_weights: weights added to the fitted cost, one per observation coordinate
            (``None``: the fitted cost alone), for what the reward leaves free until a failure
            (the cart's position).
        min_action_weight: floor of the fitted action weights (a strictly convex plan).
    """

    algo: ClassVar[str] = "dkuc"

    total_steps: int = 15_000
    lift_dim: int = 32
    lift_hidden: tuple[int, ...] = (128, 128)
    lift_activation: str = "elu"
    prediction_horizon: int = 10
    lifted_weight: float = 1.0
    goal_weighting: float = 0.0
    model_lr: float = 1e-3
    batch_size: int = 128
    buffer_size: int = 200_000
    warmup_steps: int = 3_000
    steps_per_round: int = 25
    updates_per_step: float = 0.25
    exploration_std: float = 0.1
    reset_probability: float = 0.0
    mpc_horizon: int = 30
    terminal_weight: float = 1.0
    qp_iterations: int = 30
    cost_obs_weights: tuple[float, ...] | None = None
    min_action_weight: float = 1e-4

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int("lift_dim", self.lift_dim, 0)
        self.lift_hidden = _layer_widths("lift_hidden", self.lift_hidden, allow_empty=True)
        for name in (
            "prediction_horizon",
            "batch_size",
            "buffer_size",
            "steps_per_round",
            "mpc_horizon",
            "qp_iterations",
        ):
            check_int(name, getattr(self, name))
        check_int("warmup_steps", self.warmup_steps)  # the first model is fitted on it
        for name in ("model_lr", "updates_per_step", "min_action_weight"):
            check_positive(name, getattr(self, name))
        for name in ("lifted_weight", "goal_weighting", "exploration_std", "terminal_weight"):
            check_nonnegative(name, getattr(self, name))
        check_real("reset_probability", self.reset_probability, low=0.0, high=1.0, high_open=True)
        if self.cost_obs_weights is not None:
            if not isinstance(self.cost_obs_weights, (tuple, list)):
                raise ValueError(
                    f"cost_obs_weights must be a sequence of numbers, got {self.cost_obs_weights!r}."
                )
            self.cost_obs_weights = tuple(
                check_nonnegative(f"cost_obs_weights[{i}]", w)
                for i, w in enumerate(self.cost_obs_weights)
            )
        if self.total_steps <= self.warmup_frames:
            raise ValueError(
                f"total_steps={self.total_steps} ends within the random warm-up of "
                f"{self.warmup_frames} frames (warmup_steps rounded up to whole rounds of "
                f"num_envs * steps_per_round = {self.frames_per_round} frames): raise "
                "total_steps or lower warmup_steps."
            )


def _check_box_corners(config, low_name: str, high_name: str, *, strict: bool) -> None:
    """Checks the box ``(config.<low_name>, config.<high_name>)`` (both given) and stores both
    corners as tuples of floats: sequences of finite numbers of one length with ``low < high``
    (``strict``) or ``low <= high`` in every coordinate."""
    for name in (low_name, high_name):
        value = getattr(config, name)
        if not isinstance(value, (tuple, list)):
            raise ValueError(f"{name} must be a sequence of numbers, got {value!r}.")
        setattr(config, name, tuple(check_real(f"{name}[{i}]", v) for i, v in enumerate(value)))
    low, high = getattr(config, low_name), getattr(config, high_name)
    below = (lambda lo, hi: lo < hi) if strict else (lambda lo, hi: lo <= hi)
    if len(low) != len(high) or not all(below(lo, hi) for lo, hi in zip(low, high)):
        raise ValueError(
            f"{low_name} and {high_name} must have the same length with low "
            f"{'<' if strict else '<='} high everywhere, got {low!r} and {high!r}."
        )


def _layer_widths(name: str, widths, *, allow_empty: bool = False) -> tuple[int, ...]:
    """Hidden layer widths as a tuple of integers >= 1 (a ValueError naming ``name``)."""
    if (
        not isinstance(widths, (tuple, list))
        or (not widths and not allow_empty)
        or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in widths)
    ):
        many = (
            "integer layer widths >= 1" if allow_empty else "one or more integer layer widths >= 1"
        )
        raise ValueError(f"{name} must be {many}, got {widths!r}.")
    return tuple(int(h) for h in widths)


def _bool_fields(cls: type) -> tuple[str, ...]:
    """The names of a config class's fields annotated ``bool`` (the annotations are strings
    here: ``from __future__ import annotations``)."""
    return tuple(f.name for f in dataclasses.fields(cls) if f.type == "bool")


def parse_value(text: str) -> Any:
    """A setting written on a command line (``--set KEY=VALUE``), read as the value it spells.

    JSON first (``true``, ``0.5``, ``1e-3``, ``[1, 2]``, ``"near"``), then a Python literal
    (``True`` / ``False`` / ``None``, ``'lstsq'``, ``(1, 2)``; read by :func:`ast.literal_eval`,
    which runs no code), else the text itself (``near``). Lists become tuples, as the configs
    store sequences.

    Examples:
        >>> parse_value("True"), parse_value("3e-4"), parse_value("[1, 2]"), parse_value("near")
        (True, 0.0003, (1, 2), 'near')
    """
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            return text
    return tuple(value) if isinstance(value, list) else value


def parse_assignment(item: str, *, flag: str = "--set", form: str = "KEY=VALUE") -> tuple[str, Any]:
    """One ``KEY=VALUE`` item of a command line's ``flag``: ``(KEY, parse_value(VALUE))``.

    The value may itself contain ``=`` (the first one splits). An item without ``=`` or with
    an empty key is a ValueError naming ``flag``, the expected ``form`` and the item.

    Examples:
        >>> parse_assignment("bandwidth_scales=[1, 2]")
        ('bandwidth_scales', (1, 2))
    """
    key, sep, value = str(item).partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"{flag} expects {form}, got {item!r}.")
    return key, parse_value(value)


def parse_assignments(
    items: Sequence[str], *, flag: str = "--set", fields: Iterable[str] | None = None
) -> dict[str, Any]:
    """``KEY=VALUE`` items of ``flag`` as a dict (each read by :func:`parse_assignment`).

    With ``fields``, a key outside them is a ValueError that lists them.

    Examples:
        >>> parse_assignments(["critic_fit=lstsq", "symmetry=True"])
        {'critic_fit': 'lstsq', 'symmetry': True}
    """
    allowed = None if fields is None else sorted(fields)
    out: dict[str, Any] = {}
    for item in items:
        key, value = parse_assignment(item, flag=flag)
        if allowed is not None and key not in allowed:
            raise ValueError(f"{flag} {item!r}: unknown key {key!r}; expected one of {allowed}.")
        out[key] = value
    return out


def field_docs(cls: type) -> dict[str, str]:
    """The documentation of each field of a config class, read from the ``Attributes:``
    sections of its docstring and its bases' (one line per field; ``a, b: text`` documents
    both). The CLI's ``--help`` is generated from it, so a field and its flag cannot drift.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        text = inspect.getdoc(klass) if klass.__doc__ else None
        if not text or "Attributes:" not in text:
            continue
        section = text.split("Attributes:", 1)[1].splitlines()
        names, lines = None, []
        for line in [*section, ""]:
            entry = re.match(r"^    ([a-z_][a-z0-9_, ]*):(?: (.*))?$", line)
            if entry or not line.startswith("    "):
                if names:
                    for name in names:
                        docs[name] = " ".join(lines)
                names, lines = None, []
                if entry:
                    names = [n.strip() for n in entry.group(1).split(",")]
                    lines = [entry.group(2) or ""]
                elif line.strip():
                    break  # the next section
            else:
                lines.append(line.strip())
    return {k: re.sub(r"``([^`]*)``", r"\1", v).strip() for k, v in docs.items()}


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuilds a config from :meth:`TrainConfig.to_dict` output."""
    if not isinstance(data, dict):
        raise ValueError(
            f"a stored config must be a JSON object of settings, got a {type(data).__name__}."
        )
    data = dict(data)
    from sdec_trl.training.registry import get_algorithm

    algo = data.pop("algo", "sac")
    cls = get_algorithm(algo, "in the stored config").config_class
    if "reward_scale" in data and "reward_scale" not in {f.name for f in dataclasses.fields(cls)}:
        # configs of 0.2 and earlier stored the (unused) reward_scale of Algorithm 1
        if data.pop("reward_scale") != 1.0:
            raise ValueError(f"the stored {algo} config scales rewards, which {algo} does not.")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"the stored {algo} config has unknown fields {unknown}.")
    for name in _bool_fields(cls):
        # `sdec-trl benchmark --set flag=True` stored the string "True" before bool fields were
        # checked; the run used the string's truthiness, so that is what the stored value means
        if isinstance(data.get(name), str):
            data[name] = bool(data[name])
    return cls(**data)


def load_config(path: str | Path) -> TrainConfig:
    """Reads a ``config.json`` written by :meth:`TrainConfig.save`.

    Raises:
        ValueError: the file is not JSON, not an object, or not a valid config.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not a JSON config file ({err}).") from None
    try:
        return config_from_dict(data)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path} is not a sdec-trl config: {err}") from None
