"""The DKUC baseline (deep Koopman with control + MPC), trained from interaction with TorchRL.

ControlEnv (batched) -> Collector (``warmup_steps`` of uniformly random actions, then the MPC
on the current model with Gaussian exploration, TorchRL's ``AdditiveGaussianModule``) ->
TensorDictReplayBuffer with a ``SliceSampler`` (windows of ``prediction_horizon`` consecutive
steps of one trajectory) -> :class:`~sdec_trl.losses.KoopmanLoss` -> Adam on the model.

At the end of the warm-up the model is initialised from the data: the normalisation of the
observations, then ``A, B, c`` by least squares on the initial lifting
(:meth:`~sdec_trl.modules.KoopmanModel.fit_linear_`); the quadratic cost of the MPC is fitted
to the reward on the same states (:func:`~sdec_trl.baselines.koopman_mpc.fit_quadratic_cost`).
Each evaluation also logs the model's open-loop prediction error on held-out trajectories of the
current controller (``model/heldout_rmse_k``: new episodes on the evaluation system, from a
seed of their own, never trained on).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from sdec_trl.baselines.koopman_mpc import LinearMPC, QuadraticCost, fit_quadratic_cost
from sdec_trl.envs import ControlEnv, DiscountedResets
from sdec_trl.losses import KoopmanLoss
from sdec_trl.modules import KoopmanModel
from sdec_trl.training.checkpoint import load_replay_buffer_state, replay_buffer_state
from sdec_trl.training.config import DKUCConfig
from sdec_trl.training.registry import Algorithm, register_algorithm
from sdec_trl.training.trainer import RoundsTrainer

__all__ = ["DKUCTrainer", "make_dkuc_components"]

#: the prediction steps at which the held-out error is logged (those within the horizon)
HELDOUT_STEPS = (1, 10, 50)


def make_dkuc_components(config: DKUCConfig, system, device=None) -> dict[str, Any]:
    """The Koopman model, its loss, the MPC and its TorchRL policy (``"actor"``).

    The cost starts as a placeholder (zero state weights) until the trainer fits it to the
    reward at the end of the warm-up; a saved run restores the fitted one.
    """
    model = KoopmanModel(
        system.obs_dim,
        system.action_dim,
        lift_dim=config.lift_dim,
        hidden=config.lift_hidden,
        activation=config.lift_activation,
    )
    if config.cost_obs_weights is not None and len(config.cost_obs_weights) != system.obs_dim:
        raise ValueError(
            f"cost_obs_weights must hold one weight per observation coordinate "
            f"({system.obs_dim} for {system.name}), got {len(config.cost_obs_weights)}."
        )
    ref_obs = torch.zeros(system.obs_dim)
    ref_action = torch.zeros(system.action_dim)
    if system.target_state is not None:
        ref_obs = system.observe(system.target_state[None])[0]
        ref_action = system.target_action
    cost = QuadraticCost(
        torch.zeros(system.obs_dim), torch.ones(system.action_dim), ref_obs, ref_action
    )
    mpc = LinearMPC(
        model,
        cost,
        system.action_low,
        system.action_high,
        horizon=config.mpc_horizon,
        terminal_weight=config.terminal_weight,
        max_iter=config.qp_iterations,
    ).to(device)
    actor = TensorDictModule(mpc, in_keys=["observation"], out_keys=["action"])
    loss = KoopmanLoss(model, lifted_weight=config.lifted_weight)
    return {"model": model, "cost": cost, "mpc": mpc, "actor": actor, "loss": loss}


class DKUCTrainer(RoundsTrainer):
    """Trains the DKUC baseline: a deep Koopman model from interaction, controlled by MPC.

    Args:
        config (DKUCConfig): the run's configuration.
        run_dir (str or Path): the run folder.
        resume, overwrite, progress, system: see :class:`~sdec_trl.training.trainer.Trainer`.

    Examples:
        >>> import tempfile
        >>> from sdec_trl.training import DKUCConfig, DKUCTrainer
        >>> config = DKUCConfig(system="pendulum", total_steps=600, warmup_steps=400,
        ...                     num_envs=4, eval_every=600, eval_episodes=4, lift_dim=4,
        ...                     lift_hidden=(16,), batch_size=16, mpc_horizon=10, threads=1)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     summary = DKUCTrainer(config, tmp, progress=False).train()
        >>> summary["frames"]
        600
    """

    config_class = DKUCConfig

    def build(self) -> None:
        cfg, system, device = self.config, self.train_system, self.device
        system.require_target("DKUC (its MPC cost is fitted about the target)")
        base = ControlEnv(system, num_envs=cfg.num_envs, device=device, seed=cfg.seed)
        self.base_env = base
        self.resets = None
        env = base
        if cfg.reset_probability > 0:
            self.resets = DiscountedResets(1.0 - cfg.reset_probability, seed=cfg.seed + 2)
            env = TransformedEnv(base, self.resets)
        parts = make_dkuc_components(cfg, system, device=device)
        self.model, self.mpc, self.actor, self.loss = (
            parts[k] for k in ("model", "mpc", "actor", "loss")
        )
        half_width = float((system.action_high - system.action_low).mean()) / 2
        sigma = cfg.exploration_std * half_width
        self.noise = AdditiveGaussianModule(
            base.action_spec_unbatched,
            sigma_init=sigma,
            sigma_end=sigma,
            annealing_num_steps=1,
            device=device,
        )
        self.explorer = TensorDictSequential(self.actor, self.noise)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.model_lr)
        H = cfg.prediction_horizon
        self.replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size, device=device),
            sampler=SliceSampler(
                slice_len=H,
                traj_key=("collector", "traj_ids"),
                step_key="episode_step",
                fragmented=True,
                strict_length=True,
            ),
        )
        self.build_collector(env, self.explorer)
        self.fitted = False
        self.cost_fit_rmse = float("nan")

    def policy(self):
        return self.actor

    # ------------------------------------------------------------------ training
    @torch.no_grad()
    def _initialise_model(self) -> dict[str, float]:
        """The model's normalisation and least-squares ``A, B, c``, and the MPC's cost,
        from the warm-up's transitions."""
        cfg, system = self.config, self.train_system
        data = self.replay_buffer.storage[: len(self.replay_buffer)]
        obs, action = data.get("observation"), data.get("action")
        next_obs = data.get(("next", "observation"))
        self.model.set_normalization(torch.cat([obs, next_obs]))
        residual = self.model.fit_linear_(obs, action, next_obs)
        weights = 0.0 if cfg.cost_obs_weights is None else cfg.cost_obs_weights
        cost, rmse = fit_quadratic_cost(
            system,
            data.get("state"),
            action,
            obs_weight=weights,
            min_action_weight=cfg.min_action_weight,
        )
        self.mpc.cost.load_state_dict(cost.state_dict())
        self.mpc.refresh()
        self.fitted = True
        self.cost_fit_rmse = rmse
        return {"model/linear_fit_residual": float(residual), "model/cost_fit_rmse": rmse}

    def _windows(self, n: int):
        H, B = self.config.prediction_horizon, self.config.batch_size
        sample = self.replay_buffer.sample(n * B * H).select(*self.loss.in_keys)
        windows = sample.reshape(n, B, H)
        if self.config.goal_weighting:
            first = windows.get("observation")[:, :, 0]
            zero = torch.zeros(*first.shape[:-1], self.model.action_dim, device=first.device)
            cost = self.mpc.cost(first, zero)
            cost = cost - cost.min()
            scale = cost.mean().clamp_min(1e-12)
            weight = torch.exp(-self.config.goal_weighting * cost / scale)
            windows.set(self.loss.tensor_keys.weight, weight[..., None].expand(n, B, H))
        return windows

    def train_round(self) -> dict[str, float]:
        batch = next(self._batches)
        frames = batch.numel()
        self.frames += frames
        self.replay_buffer.extend(batch.reshape(-1))
        if self.frames < self.warmup_frames:
            return {}
        metrics: dict[str, float] = {}
        if not self.fitted:
            metrics.update(self._initialise_model())
        n = self.updates_due(frames)
        if n:
            windows = self._windows(n)
            terms = []
            for i in range(n):
                out = self.loss(windows[i])
                total = out["loss_state"] + out["loss_lifted"]
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                self.optimizer.step()
                terms.append(out.detach())
                self.num_updates += 1
            stacked = torch.stack(terms)
            first = self.num_updates - n
            losses = stacked.select("loss_state", "loss_lifted")
            finite = torch.stack([torch.isfinite(v) for v in losses.values()]).all(0)
            if not bool(finite.all()):
                bad = int((~finite).nonzero()[0, 0])
                self.check_finite(
                    {k: v[bad] for k, v in losses.items()},
                    f"update {first + bad + 1}",
                    self.frames,
                    self.run,
                )
            metrics.update({f"train/{k}": float(v.mean()) for k, v in stacked.items()})
            self.mpc.refresh()
        metrics["train/updates"] = float(self.num_updates)
        metrics["model/spectral_radius"] = float(
            torch.linalg.eigvals(self.model.A.detach().double()).abs().max()
        )
        metrics["train/reward_mean"] = float(batch.get(("next", "reward")).mean())
        return metrics

    # ------------------------------------------------------------------ evaluation
    def _evaluate_and_log(self):
        result = super()._evaluate_and_log()
        for k, value in self.heldout_error().items():
            self.logger.log_scalar(f"model/heldout_rmse_{k}", value, step=self.frames)
        return result

    @torch.no_grad()
    def heldout_error(self, num_episodes: int = 10) -> dict[int, float]:
        """The model's ``k``-step open-loop prediction error (:data:`HELDOUT_STEPS`) on
        ``num_episodes`` new episodes of the current controller on the evaluation system
        (seed ``eval_seed + 1``: neither the protocol's starts nor training data)."""
        system = self.eval_system
        env = ControlEnv(
            system, num_envs=num_episodes, device=self.device, seed=self.config.eval_seed + 1
        )
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            traj = env.rollout(system.horizon, self.actor, break_when_any_done=False)
        done = traj.get(("next", "done"))[..., 0]
        valid = (torch.cumsum(done.to(torch.int64), 1) - done.to(torch.int64)) == 0
        steps = [k for k in HELDOUT_STEPS if k <= system.horizon]
        err = self.model.prediction_error(
            traj.get("observation"),
            traj.get("action"),
            traj.get(("next", "observation")),
            max(steps),
            valid=valid,
        )
        return {k: float(err[k - 1]) for k in steps}

    # ------------------------------------------------------------------ checkpoints
    def algo_state_dict(self) -> dict[str, Any]:
        return {
            "mpc": self.mpc.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay_buffer": replay_buffer_state(self.replay_buffer),
            **self.collection_state_dict(),
            "resets_rng": None if self.resets is None else self.resets.generator.get_state(),
            "fitted": self.fitted,
            "cost_fit_rmse": self.cost_fit_rmse,
        }

    def load_algo_state_dict(self, state: dict[str, Any]) -> None:
        self.mpc.load_state_dict(state["mpc"])
        self.mpc.refresh()
        self.optimizer.load_state_dict(state["optimizer"])
        load_replay_buffer_state(self.replay_buffer, state["replay_buffer"])
        self.load_collection_state_dict(state)
        if self.resets is not None:
            self.resets.generator.set_state(state["resets_rng"])
        self.fitted = bool(state["fitted"])
        self.cost_fit_rmse = float(state["cost_fit_rmse"])


def _load_dkuc_policy(parts: dict[str, Any], algo_state: dict[str, Any]) -> None:
    parts["mpc"].load_state_dict(algo_state["mpc"])
    parts["mpc"].refresh()


register_algorithm(
    Algorithm(
        "dkuc",
        DKUCConfig,
        DKUCTrainer,
        make_dkuc_components,
        _load_dkuc_policy,
        "Deep Koopman with control + MPC: a lifted linear model learned from interaction",
    )
)
