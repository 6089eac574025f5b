"""The SDEC-SAC training pipeline (and its MLP-critic baseline), built from TorchRL pieces.

ControlEnv (batched) -> Collector (warm-up with random actions, then the actor through
:class:`~sdec_trl.modules.TanhNormalPolicy`) -> TensorDictReplayBuffer
(LazyTensorStorage) -> SpectralSACLoss -> one Adam step for actor, critic and temperature ->
the Polyak update of SoftUpdate's target critic (the last three as one compiled
:class:`~sdec_trl.training.fused_update.FusedUpdate`, see :meth:`SACTrainer._update`); the shared
:class:`~sdec_trl.training.trainer.Trainer` adds the evaluation protocol, CSV logs,
checkpoints and the progress bar.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.postprocs import MultiStep
from torchrl.envs import (
    Compose,
    ExplorationType,
    RewardScaling,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.objectives import SoftUpdate

from sdec_trl.baselines import lqr_value_prior, lqr_weights
from sdec_trl.envs import ControlEnv, ExploringStarts
from sdec_trl.losses import SpectralSACLoss
from sdec_trl.modules import MLPCritic, SpectralCritic, TanhNormalPolicy, make_actor
from sdec_trl.systems import make_system
from sdec_trl.training.checkpoint import load_replay_buffer_state, replay_buffer_state
from sdec_trl.training.components import make_features, warmup_landmarks
from sdec_trl.training.config import SACConfig
from sdec_trl.training.fused_update import FusedUpdate
from sdec_trl.training.registry import Algorithm, register_algorithm
from sdec_trl.training.trainer import RoundsTrainer
from sdec_trl.transforms import SymmetrizedFeatures

__all__ = ["SACTrainer", "make_sac_components"]


def make_sac_components(config: SACConfig, system, device=None) -> dict[str, Any]:
    """The actor, critic and loss of a SAC run (no environment): what ``eval`` also rebuilds.

    ``config.reward_scale`` acts in two places that must agree, both built here: the critic's
    coefficient ``c`` of ``Q = c r + gamma (...)`` and the training environment's
    ``RewardScaling`` transform (``"reward_transform"``, ``None`` when the scale is 1).
    """
    if config.symmetry:  # before make_actor, so the error names the config's option
        system.require_reflection("symmetry=True")
    actor = make_actor(
        system,
        hidden=config.actor_hidden,
        activation=config.actor_activation,
        device=device,
        equivariant=config.symmetry,
    )
    if config.features == "mlp":
        critic = MLPCritic(system.obs_dim, system.action_dim, hidden=config.critic_hidden)
        in_keys = ["observation", "action"]
    else:
        heads = config.num_critics if config.independent_heads else 1
        features = make_features(config, system, num_features=config.num_features * heads)
        if config.symmetry:
            features = SymmetrizedFeatures(features)
        prior = None
        if config.value_prior:
            system.require_target("value_prior (the discounted LQR cost-to-go about the goal)")
            prior = _value_prior(config, system)
        critic = SpectralCritic(
            features,
            normalize=config.normalize,
            scale=config.feature_scale,
            reward_scale=config.reward_scale,
            heads=heads,
            value_prior=prior,
        )
        in_keys = ["state", "action"]
    qvalue = TensorDictModule(critic, in_keys=in_keys, out_keys=["state_action_value"]).to(device)
    loss = SpectralSACLoss(
        actor,
        qvalue,
        num_qvalue_nets=config.num_critics,
        alpha_init=config.alpha_init,
        target_entropy="auto" if config.target_entropy is None else config.target_entropy,
        loss_function="l2",
        critic_ridge=config.critic_ridge,
        value_max=_value_max(config, system),
        actor_horizon=config.actor_horizon,
    )
    loss.make_value_estimator(gamma=system.gamma)
    if config.value_prior:
        # the heads fit the residual V - V_0: they start at zero, so the first critic is the
        # prior's Q (a random head would add a function larger than V_0's differences)
        # (the target's copy is made from these when first read, so it starts at zero too)
        with torch.no_grad():
            loss.qvalue_network_params["module", "head", "weight"].zero_()
            loss.qvalue_network_params["module", "head", "bias"].zero_()
    scaling = None
    if config.reward_scale != 1.0:
        scaling = RewardScaling(loc=0.0, scale=config.reward_scale)
    return {"actor": actor, "critic": qvalue, "loss": loss, "reward_transform": scaling}


def _value_prior(config: SACConfig, system):
    """``value_prior``: the discounted LQR cost-to-go of ``system`` with the LQR controller's
    weights (what the critic is built with, and what an annealed training cost moves it to)."""
    return lqr_value_prior(system, floor=config.value_prior_floor, **lqr_weights(system))


def _value_max(config: SACConfig, system) -> float | None:
    """With ``config.value_cap``, the largest discounted return of the (scaled) training
    rewards from any state: ``c * reward_max / (1 - gamma)``, or, for a negative bound on a
    system whose episodes can end, ``c * reward_max`` (an episode ending after one step earns
    more than an endless one); ``None`` without the option."""
    if not config.value_cap:
        return None
    if system.reward_max is None:
        raise ValueError(
            f"value_cap=True needs a bound on the rewards, but system {system.name!r} has "
            "reward_max=None; give ControlSystem(reward_max=...) or leave value_cap False."
        )
    if system.reward_max < 0 and system.has_termination:
        return config.reward_scale * system.reward_max
    return config.reward_scale * system.reward_max / (1.0 - system.gamma)


class SACTrainer(RoundsTrainer):
    """Trains SDEC-SAC (``features = "rff" | "nystrom"``) or the MLP baseline (``"mlp"``).

    Args:
        config (SACConfig): the run's configuration.
        run_dir (str or Path): the run folder.
        resume, overwrite, progress: see :class:`~sdec_trl.training.trainer.Trainer`.

    Examples:
        >>> import tempfile
        >>> from sdec_trl.training import SACConfig, SACTrainer
        >>> config = SACConfig(system="pendulum", total_steps=400, warmup_steps=200, num_envs=4,
        ...                    eval_every=400, eval_episodes=4, num_features=64, batch_size=32,
        ...                    actor_hidden=(32, 32), threads=1, compile=False)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     summary = SACTrainer(config, tmp, progress=False).train()
        >>> summary["frames"]
        400
    """

    config_class = SACConfig

    def build(self) -> None:
        cfg, system, device = self.config, self.train_system, self.device
        base = ControlEnv(system, num_envs=cfg.num_envs, device=device, seed=cfg.seed)
        self.base_env = base
        parts = make_sac_components(cfg, system, device=device)
        transforms = []
        # start_probability: a share of the training episodes starts in a box (exploring starts)
        self.starts = None
        if cfg.start_probability > 0:
            self.starts = ExploringStarts(
                system, cfg.start_low, cfg.start_high, cfg.start_probability, seed=cfg.seed + 3
            )
            transforms.append(self.starts)
        if parts["reward_transform"] is not None:
            transforms.append(parts["reward_transform"])
        env = base
        if transforms:
            env = TransformedEnv(base, Compose(*transforms))
        self.env = env
        self.actor, self.critic, self.loss = parts["actor"], parts["critic"], parts["loss"]
        self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        loss = self.loss
        groups = [
            {"params": _trainable(loss.actor_network_params), "lr": cfg.actor_lr},
            {"params": _trainable(loss.qvalue_network_params), "lr": cfg.critic_lr},
            {"params": [loss.log_alpha], "lr": cfg.alpha_lr},
        ]
        self.optimizer = torch.optim.Adam(groups, fused=device.type in ("cpu", "cuda"))
        # no batch_size here: each round draws all its minibatches at once (see train_round)
        self.replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size, device=device)
        )
        postproc = None
        self._in_keys = list(self.loss.in_keys)
        if cfg.n_steps > 1:
            postproc = MultiStep(gamma=system.gamma, n_steps=cfg.n_steps)
            # the n-step reward sum replaces "reward"; the per-step reward is logged
            steps_key = self.loss.value_estimator.tensor_keys.steps_to_next_obs
            self._in_keys += [steps_key, ("next", "original_reward")]
        # the actor's action rule without a TanhNormal object per call: the same draws and
        # actions (tested), about half the collection cost per frame (benchmarks/RESULTS.md)
        self.build_collector(env, TanhNormalPolicy(self.actor), postproc=postproc)
        # training_cost_final: the system of the current training cost (its reward relabels
        # the sampled steps; its LQR is the value prior), set by _anneal_training_cost
        self._cost: float | None = None
        self._cost_system = None
        if cfg.training_cost_final is not None:
            if self.system_options is None:
                raise ValueError(
                    "training_cost_final rebuilds the training reward of a built-in system by "
                    "name; a user's ControlSystem has no training cost to anneal."
                )
            self._in_keys.append(("next", "state"))
        # actor_average: the averaged actor that is evaluated and deployed (None: the actor)
        self.averaged_actor = None
        if cfg.actor_average:
            self.averaged_actor = copy.deepcopy(self.actor).requires_grad_(False)
        # landmark_source="warmup": the Nystrom landmarks are redrawn from the warm-up frames
        # at the end of the warm-up (_landmarks_from_warmup), before the first update
        self._landmarks_pending = cfg.landmark_source == "warmup"
        # loss, gradients, Adam and the Polyak update in one (compiled) function
        self._step = FusedUpdate(
            self.loss,
            self.optimizer,
            _TERMS[:3],
            _TERMS,
            target_updater=self.target_updater,
            compile=cfg.compile,
        )

    def policy(self):
        return self.actor if self.averaged_actor is None else self.averaged_actor

    def _evaluate_and_log(self):
        """The evaluation of :class:`~sdec_trl.training.trainer.Trainer`; with
        ``actor_average``, the actor itself too (the average is what is evaluated, chosen and
        deployed), on the same starts: ``eval/actor_return_mean`` and the record's
        ``actor_mean``, so a run shows what the average bought."""
        result = super()._evaluate_and_log()
        offset = self.goal_action_offset()
        if offset is not None:
            self.evaluations[-1]["goal_action_offset"] = offset
            self.logger.log_scalar("eval/goal_action_offset", offset, step=self.frames)
        if self.averaged_actor is not None:
            t0 = time.perf_counter()
            with self._phase("evaluation"):
                actor = self.evaluate(policy=self.actor)
            self.eval_seconds += time.perf_counter() - t0
            self.evaluations[-1]["actor_mean"] = actor.mean
            self.logger.log_scalar("eval/actor_return_mean", actor.mean, step=self.frames)
        return result

    @torch.no_grad()
    def goal_action_offset(self, policy=None) -> float | None:
        """How far the deterministic action at the system's goal is from the goal's action:
        ``max_k |pi(x*)_k - u*_k| / h_k`` with ``h`` the action box's half-widths (0: the
        policy holds the goal; 1: it pushes half the box away from it), or ``None`` for a
        system without ``target_state``. A learned policy whose critic tilts at the goal
        shows it here as a steady-state offset (issue 11, item 4); logged at every evaluation
        as ``eval/goal_action_offset``.

        Args:
            policy: the policy to probe; defaults to the deployed one (:meth:`policy`).
        """
        system = self.train_system
        if system.target_state is None:
            return None
        policy = self.policy() if policy is None else policy
        state = system.target_state.to(device=self.device, dtype=torch.float32).unsqueeze(0)
        td = TensorDict(
            {"state": state, "observation": system.observe(state)},
            batch_size=[1],
            device=self.device,
        )
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = policy(td).get("action")[0].to(torch.float64)
        low, high = (b.to(action) for b in (system.action_low, system.action_high))
        target = system.target_action.to(action)
        return float(((action - target).abs() / ((high - low) / 2)).max())

    def _average_actor(self, updates: int) -> None:
        """``actor_average``: moves the averaged actor toward the actor, as ``updates`` steps
        of ``theta_bar <- theta_bar + tau (theta - theta_bar)`` would."""
        weight = 1.0 - (1.0 - self.config.actor_average) ** updates
        with torch.no_grad():
            averaged = list(self.averaged_actor.parameters())
            torch._foreach_lerp_(averaged, list(self.actor.parameters()), weight)

    def _update(self, batch) -> torch.Tensor:
        """One gradient step; returns the detached ``_TERMS`` (checked once per round).

        The whole path of one update: ``self._step`` (a compiled
        :class:`~sdec_trl.training.fused_update.FusedUpdate`) calls
        ``SpectralSACLoss.forward(batch)`` (losses/sac.py: the soft Bellman target, the critic,
        actor and temperature losses), takes ``torch.autograd.grad`` of their sum over the
        parameters of ``self.optimizer`` (actor, critic head, ``log_alpha``), applies Adam to
        each in place, and, every ``target_update_every`` updates, moves the target critic
        ``target <- target + tau (critic - target)`` (what ``SoftUpdate.step`` would do).
        """
        every = self.config.target_update_every
        terms = self._step(batch, update_target=(self.num_updates + 1) % every == 0)
        self.num_updates += 1
        return terms

    def train_round(self) -> dict[str, float]:
        cfg = self.config
        batch = next(self._batches)
        frames = batch.numel()
        self.frames += frames
        # critic_fit="lstsq": from critic_fit_after frames on, the heads are solved after each
        # round (fit_critic) and take no gradient step (Adam with learning rate 0 leaves them)
        fitting = cfg.critic_fit == "lstsq" and self.frames > cfg.critic_fit_after
        factor = lr_factor(self.frames, cfg.total_steps, cfg.lr_decay)
        groups = self.optimizer.param_groups
        groups[0]["lr"] = factor * cfg.actor_lr
        groups[1]["lr"] = 0.0 if fitting else factor * cfg.critic_lr
        groups[2]["lr"] = factor * cfg.alpha_lr
        self.replay_buffer.extend(batch.reshape(-1))
        if self._landmarks_pending and self.frames >= self.warmup_frames:
            self._landmarks_from_warmup()
        if cfg.training_cost_final is not None:
            self._anneal_training_cost()
        if self.frames <= self.warmup_frames or len(self.replay_buffer) < cfg.batch_size:
            return {}
        n = self.updates_due(frames)
        if n == 0:
            return {}
        # one draw of n minibatches (i.i.d. with replacement, as n separate draws would be)
        samples = self.replay_buffer.sample(n * cfg.batch_size).select(*self._in_keys)
        samples = self._relabel(samples).reshape(n, cfg.batch_size)
        first = self.num_updates
        terms = torch.stack([self._update(samples[i]) for i in range(n)])  # [n, len(_TERMS)]
        # one synchronisation per round: a non-finite loss stops training before the next
        # checkpoint, so the last good one is kept
        finite = torch.isfinite(terms[:, :3]).all(1)
        if not bool(finite.all()):
            bad = int((~finite).nonzero()[0, 0])
            self.check_finite(
                dict(zip(_TERMS[:3], terms[bad, :3])),
                f"update {first + bad + 1}",
                self.frames,
                self.run,
            )
        self.collector.update_policy_weights_()
        if self.averaged_actor is not None:
            self._average_actor(n)
        metrics = {f"train/{k}": float(v) for k, v in zip(_TERMS, terms.mean(0))}
        if fitting:
            fit = self.loss.fit_critic(
                self._recent_frames(), cfg.critic_fit_ridge, anchor=cfg.critic_fit_anchor
            )
            metrics.update({f"train/{k}": v for k, v in fit.items()})
        metrics["train/updates"] = float(self.num_updates)
        metrics["train/lr_factor"] = factor
        if self._cost is not None:
            metrics["train/training_cost"] = self._cost
        reward_key = ("next", "original_reward" if cfg.n_steps > 1 else "reward")
        metrics["train/reward_mean"] = float(samples[-1].get(reward_key).mean())
        if self.config.features != "mlp":
            last = samples[-1]
            coverage = self.critic.module.features.coverage(last.get("state"), last.get("action"))
            metrics.update({f"diag/{k}": v for k, v in coverage.items()})
        return metrics

    @torch.no_grad()
    def _landmarks_from_warmup(self) -> None:
        """``landmark_source="warmup"``: :func:`~sdec_trl.training.components.warmup_landmarks`
        of the replay buffer's frames (the warm-up's: this runs once, when the warm-up ends)
        become the Nystrom landmarks
        (:meth:`~sdec_trl.transforms.NystromFeatures.set_landmarks`); the loss's copies of the
        feature buffers (its critic and target parameters) are overwritten with them."""
        rows = self.replay_buffer[: len(self.replay_buffer)]
        nystrom, landmarks = warmup_landmarks(
            self.critic.module.features,
            rows.get("state"),
            rows.get("action"),
            seed=self.config.seed + 5,
        )
        nystrom.set_landmarks(landmarks)
        self._sync_feature_buffers(to_loss=True)
        self._landmarks_pending = False

    @torch.no_grad()
    def _sync_feature_buffers(self, to_loss: bool) -> None:
        """Copies the critic's feature buffers into the loss's stacked copies of them (the
        critic's and the target's parameters, which a checkpoint stores), or (``to_loss=False``,
        after a checkpoint is loaded) the first copy back into the buffers the critic
        computes with."""
        loss = self.loss
        stacks = (loss.qvalue_network_params, loss.target_qvalue_network_params)
        for name, buffer in self.critic.module.named_buffers():
            if not name.startswith("features."):
                continue
            key = ("module", *name.split("."))
            if to_loss:
                for stack in stacks:
                    copy = stack.get(key)
                    copy.copy_(buffer.expand_as(copy))
            else:
                buffer.copy_(stacks[0].get(key)[0])

    def _recent_frames(self):
        """``critic_fit_samples`` draws, with replacement, from the last ``critic_window``
        frames of the replay buffer (every collected frame is stored in order, so frame ``t``
        lies at ``t mod buffer_size``)."""
        cfg, stored = self.config, len(self.replay_buffer)
        window = min(cfg.critic_window, stored)
        offsets = torch.randint(window, (cfg.critic_fit_samples,))
        index = (self.frames - window + offsets) % cfg.buffer_size
        return self._relabel(self.replay_buffer.storage[index].select(*self._in_keys))

    def _anneal_training_cost(self) -> None:
        """``training_cost_final``: moves the training cost to
        :meth:`~sdec_trl.training.SACConfig.training_cost_at` ``(self.frames)`` once it has
        drifted by 1 % (or reached its end): the training system of that cost (whose reward
        :meth:`_relabel` uses) is rebuilt and, with ``value_prior``, its LQR cost-to-go
        replaces the prior's ``P`` in the critic and its target, so the prior stays the LQR of
        the problem the heads are fitted to."""
        cfg = self.config
        cost = cfg.training_cost_at(self.frames)
        if self._cost is not None:
            drift = abs(math.log(cost / self._cost))
            if drift < 0.01 and not (cost == cfg.training_cost_final != self._cost):
                return
        self._cost = cost
        options = dict(self.system_options, training_cost=cost)
        system = self._cost_system = make_system(cfg.system, cfg.sigma, **options)
        if cfg.value_prior:
            prior = _value_prior(cfg, system)
            key = ("module", "value_prior", "P")
            with torch.no_grad():
                for params in (
                    self.loss.qvalue_network_params,
                    self.loss.target_qvalue_network_params,
                ):
                    params.get(key).copy_(prior.P.expand_as(params.get(key)))
                self.critic.module.value_prior.P.copy_(prior.P)

    def _relabel(self, samples):
        """``training_cost_final``: the sampled steps' ``("next", "reward")`` recomputed as the
        current training system's (the reward of the current cost, the failure reward on a
        failed step, times ``reward_scale``); the samples unchanged otherwise."""
        system = self._cost_system
        if system is None:
            return samples
        reward = system.reward(samples.get("state"), system.clip_action(samples.get("action")))
        reward, _ = system.failure_step(reward, samples.get(("next", "state")))
        scaled = (self.config.reward_scale * reward).unsqueeze(-1)
        samples.set(("next", "reward"), scaled.to(samples.get(("next", "reward")).dtype))
        return samples

    def algo_state_dict(self) -> dict[str, Any]:
        return {
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "target_updater": self.target_updater.state_dict(),
            "replay_buffer": replay_buffer_state(self.replay_buffer),
            "landmarks_pending": self._landmarks_pending,
            **self.collection_state_dict(),
            **({} if self.starts is None else {"starts_rng": self.starts.generator.get_state()}),
            **(
                {}
                if self.averaged_actor is None
                else {"averaged_actor": self.averaged_actor.state_dict()}
            ),
        }

    def _restore(self, state: dict[str, Any]) -> None:
        super()._restore(state)
        cfg, trained = self.config, state["config"].total_steps
        if cfg.lr_decay != 1.0 and trained != cfg.total_steps and cfg.total_steps >= self.frames:
            # the schedule runs over total_steps (lr_factor): another length re-times it here
            before = lr_factor(self.frames, trained, cfg.lr_decay)
            after = lr_factor(self.frames, cfg.total_steps, cfg.lr_decay)
            warnings.warn(
                f"resuming {self.run.path} at {self.frames} frames with total_steps "
                f"{cfg.total_steps} (its run had {trained}) re-times lr_decay={cfg.lr_decay}: the "
                f"learning rates jump from {before:.3g} to {after:.3g} times their initial values "
                f"there, so the run is not the one a single run of {cfg.total_steps} steps "
                "would have been.",
                UserWarning,
                stacklevel=4,
            )

    def load_algo_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        if self.config.features != "mlp":
            # the critic computes with its own feature buffers; the state holds the loss's
            # copies (landmark_source="warmup" redraws the Nystrom landmarks during a run)
            self._sync_feature_buffers(to_loss=False)
        self._landmarks_pending = state.get("landmarks_pending", False)
        self.optimizer.load_state_dict(state["optimizer"])
        self.target_updater.load_state_dict(state["target_updater"])
        load_replay_buffer_state(self.replay_buffer, state["replay_buffer"])
        self.load_collection_state_dict(state)
        if self.starts is not None:
            self.starts.generator.set_state(state["starts_rng"])
        if self.averaged_actor is not None:
            self.averaged_actor.load_state_dict(state["averaged_actor"])


_TERMS = (
    "loss_actor",
    "loss_qvalue",
    "loss_alpha",
    "alpha",
    "entropy",
    "q_mean",
    "target_mean",
    "td_error_rms",
)


def lr_factor(frames: int, total: int, final: float) -> float:
    """The learning rates' factor after ``frames`` of ``total``: ``1`` at the start, ``final``
    at the end, along a half cosine (``SACConfig.lr_decay``); exactly 1 throughout for
    ``final = 1``.

    Examples:
        >>> from sdec_trl.training.sac import lr_factor
        >>> [round(lr_factor(t, 100, 0.1), 3) for t in (0, 50, 100, 150)]
        [1.0, 0.55, 0.1, 0.1]
        >>> {lr_factor(t, 100, 1.0) for t in range(0, 101, 7)}
        {1.0}
    """
    progress = min(max(frames / total, 0.0), 1.0)
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _trainable(params) -> list[torch.nn.Parameter]:
    return [
        p
        for p in params.values(True, True)
        if isinstance(p, torch.nn.Parameter) and p.requires_grad
    ]


def _load_sac_policy(parts: dict[str, Any], algo_state: dict[str, Any]) -> None:
    parts["loss"].load_state_dict(algo_state["loss"])
    if "averaged_actor" in algo_state:  # actor_average: the average is the deployed policy
        parts["actor"].load_state_dict(algo_state["averaged_actor"])


register_algorithm(
    Algorithm(
        "sac",
        SACConfig,
        SACTrainer,
        make_sac_components,
        _load_sac_policy,
        "SDEC-SAC: SAC with a critic linear in the spectral features (or the MLP baseline)",
    )
)
