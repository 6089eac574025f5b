"""Algorithm 1 (SDEC): least-squares policy evaluation + natural policy gradient, with TorchRL.

Each iteration ``k``: the TorchRL ``Collector`` runs the log-linear policy ``pi_k`` on many
parallel environments (its samples follow ``pi_k``'s state distribution; optionally the
discounted occupancy measure), ``a' ~ pi_k(s')`` is drawn for every next state, the features
``phi(s, a)`` and ``phi(s', a')`` are computed, :class:`~sdec_trl.losses.LSPELoss` evaluates
``pi_k`` and :class:`~sdec_trl.losses.NaturalPolicyGradient` steps ``theta``. The shared
:class:`~sdec_trl.training.trainer.Trainer` adds evaluation, logs, checkpoints and resuming.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sdec_trl.envs import ControlEnv, DiscountedResets
from sdec_trl.losses import LSPELoss, NaturalPolicyGradient
from sdec_trl.modules import action_grid, make_loglinear_actor
from sdec_trl.training.components import make_features
from sdec_trl.training.config import NPGConfig
from sdec_trl.training.registry import Algorithm, register_algorithm
from sdec_trl.training.trainer import Trainer, TrainingDivergedError, _kept

__all__ = ["NPGTrainer", "make_npg_components"]


def make_npg_components(config: NPGConfig, system, device=None) -> dict[str, Any]:
    """The features, log-linear actor, LSPE and NPG modules of an Algorithm 1 run.

    ``device``: Algorithm 1 runs on the CPU; ``None`` or a CPU device.
    """
    if device is not None and torch.device(device).type != "cpu":
        raise ValueError("the Algorithm 1 pipeline runs on the CPU (device='cpu').")
    features = make_features(config, system)
    actor = make_loglinear_actor(features, action_grid(system, config.action_resolution))
    lspe = LSPELoss(
        features.out_features,
        gamma=system.gamma,
        ridge=config.ridge,
        num_iterations=config.lspe_iterations,
        warn_ill_conditioned=False,  # logged as lspe/condition_number instead
    )
    npg = NaturalPolicyGradient(actor, lspe, step_size=config.step_size)
    return {"features": features, "actor": actor, "lspe": lspe, "npg": npg}


class NPGTrainer(Trainer):
    """Trains the log-linear policy of Algorithm 1.

    Examples:
        >>> import tempfile
        >>> from sdec_trl.training import NPGConfig, NPGTrainer
        >>> config = NPGConfig(system="pendulum", num_envs=20, samples_per_iteration=400,
        ...                    total_steps=800, eval_every=800, eval_episodes=4,
        ...                    num_features=32, action_resolution=5, threads=1)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     summary = NPGTrainer(config, tmp, progress=False).train()
        >>> summary["frames"]
        800
    """

    config_class = NPGConfig

    def build(self) -> None:
        cfg, system, device = self.config, self.train_system, self.device
        if device.type != "cpu":
            raise ValueError("the Algorithm 1 pipeline runs on the CPU (device='cpu').")
        base = ControlEnv(system, num_envs=cfg.num_envs, seed=cfg.seed)
        self.base_env = base
        self.resets = DiscountedResets(system.gamma, seed=cfg.seed + 2) if cfg.occupancy else None
        env = TransformedEnv(base, self.resets) if self.resets is not None else base
        parts = make_npg_components(cfg, system)
        self.features, self.actor = parts["features"], parts["actor"]
        self.lspe, self.npg = parts["lspe"], parts["npg"]
        steps = -(-cfg.samples_per_iteration // cfg.num_envs)
        self.steps_per_iteration = steps
        self.collector = Collector(
            env,
            self.actor,
            frames_per_batch=cfg.num_envs * (cfg.burn_in + steps),
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
            auto_register_policy_transforms=False,
        )
        self._batches = iter(self.collector)
        self.iteration = 0

    def policy(self):
        return self.actor

    @property
    def updates(self) -> int:
        return self.iteration

    @torch.no_grad()
    def samples(self):
        """One batch of fresh samples of ``pi_k`` with ``phi(s, a)``, ``a' ~ pi_k(s')``, ``phi(s', a')``."""
        batch = next(self._batches)
        self.frames += batch.numel()
        data = batch[:, self.config.burn_in :].reshape(-1)
        data.set("features", self.features.phi(data.get("state"), data.get("action")))
        nxt = data.get("next")
        with set_exploration_type(ExplorationType.RANDOM):
            next_action = self.actor(nxt.select("state").clone())["action"]
        nxt.set("action", next_action)
        nxt.set("features", self.features.phi(nxt.get("state"), next_action))
        return data

    def train_round(self) -> dict[str, float]:
        data = self.samples()
        initial = self.lspe.weight.detach().clone() if self.config.warm_start else None
        solution = self.lspe.solve(data, initial=initial)
        self.npg.apply_step(solution.weight)
        self.iteration += 1
        self._check_policy(data.get("state"), solution)
        metrics = solution.as_dict()
        metrics["npg/iteration"] = float(self.iteration)
        metrics["npg/theta_norm"] = float(self.npg.policy.theta.norm())
        metrics["train/reward_mean"] = float(data.get(("next", "reward")).mean())
        return metrics

    def _check_policy(self, states: torch.Tensor, solution) -> None:
        """Raises :class:`TrainingDivergedError` when the new policy's logits on this batch's
        states are not finite (LSPE's fixed-point iteration diverged and the NPG step carried it
        into ``theta``), instead of a NaN probability at the next collection."""
        policy = self.npg.policy
        with torch.no_grad():
            finite = bool(torch.isfinite(policy(states[:: max(1, len(states) // 256)])).all())
        if finite:
            return
        raise TrainingDivergedError(
            f"Algorithm 1 diverged at iteration {self.iteration}, frame {self.frames}: the "
            f"policy's logits are not finite (|theta| = {float(policy.theta.norm()):.3g}; LSPE "
            f"Bellman residual {float(solution.bellman_residual.max()):.3g}, fixed-point "
            f"residual {float(solution.fixed_point_residual.max()):.3g}); training stopped and "
            f"{_kept(self.run)}. Use a smaller step_size, a larger ridge, fewer "
            "lspe_iterations or fewer / wider features.",
            function="lspe",
            phase="training",
            frame=self.frames,
        )

    def algo_state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "lspe": self.lspe.state_dict(),
            **self.collection_state_dict(),
            "resets_rng": None if self.resets is None else self.resets.generator.get_state(),
            "iteration": self.iteration,
        }

    def load_algo_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.lspe.load_state_dict(state["lspe"])
        self.load_collection_state_dict(state)
        if self.resets is not None:
            self.resets.generator.set_state(state["resets_rng"])
        self.iteration = int(state["iteration"])


def _load_npg_policy(parts: dict[str, Any], algo_state: dict[str, Any]) -> None:
    parts["actor"].load_state_dict(algo_state["actor"])


register_algorithm(
    Algorithm(
        "npg",
        NPGConfig,
        NPGTrainer,
        make_npg_components,
        _load_npg_policy,
        "Algorithm 1: least-squares policy evaluation + natural policy gradient",
    )
)
