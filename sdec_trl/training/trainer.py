"""The training driver every algorithm shares: run folder, seeding, evaluation, logs, checkpoints.

An algorithm subclasses :class:`Trainer` and implements four things: :meth:`Trainer.build`
(modules, loss, optimiser, collector), :meth:`Trainer.train_round` (collect, update; advance
``self.frames``), :meth:`Trainer.policy` (what the evaluation protocol runs) and the pair
:meth:`Trainer.algo_state_dict` / :meth:`Trainer.load_algo_state_dict`. Everything else (the
run folder and its refusal to clobber another run, resuming exactly, the 50-episode evaluation,
CSV logging with TorchRL's CSVLogger, atomic checkpoints, the progress bar, the stop on a
non-finite loss) lives here once.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from pathlib import Path
from typing import Any

import torch
from torchrl.collectors import Collector
from torchrl.record.loggers import CSVLogger

from sdec_trl.errors import NonFiniteError
from sdec_trl.evaluation import EvaluationResult, evaluate_policy
from sdec_trl.systems import SYSTEMS, ControlSystem, is_system_spec, make_system
from sdec_trl.training.config import TrainConfig
from sdec_trl.training.run import LOG_NAME, RunDirectory

__all__ = ["RoundsTrainer", "Trainer", "TrainingDivergedError", "resolve_device"]


class TrainingDivergedError(NonFiniteError):
    """Training met a non-finite value (a loss, a next state, a reward) and stopped; the last
    good checkpoint is kept. The message names the frame, the phase (training or evaluation),
    the offending function and the checkpoint."""


def _busy_cores(window: float = 0.1) -> float | None:
    """Cores kept busy by everything on the machine over ``window`` seconds (``/proc/stat``),
    or None where that cannot be read."""

    def sample():
        with open("/proc/stat") as fh:
            values = [float(v) for v in fh.readline().split()[1:]]
        return sum(values), values[3] + (values[4] if len(values) > 4 else 0.0)  # total, idle

    try:
        total0, idle0 = sample()
        time.sleep(window)
        total1, idle1 = sample()
    except (OSError, ValueError, IndexError):
        return None
    if total1 <= total0:
        return None
    return (1.0 - (idle1 - idle0) / (total1 - total0)) * (os.cpu_count() or 1)


def resolve_threads(requested: int | None) -> int:
    """Sets and returns torch's intra-op thread count for a run.

    ``requested`` is used as given. ``None`` takes the cores idle when the run starts (busy
    cores measured over 0.1 s), at most torch's default and at least one: a thread pool with a
    thread that has no core waits for it at every parallel region (benchmarks/RESULTS.md,
    "Threads": a 6,000-step pendulum run beside one other single-threaded job took 107 s with
    two threads, 29 s with one and 27 s by default; 24 s, 27 s and 26 s on the idle machine).
    """
    if requested is None:
        busy = _busy_cores()
        default = torch.get_num_threads()
        free = (os.cpu_count() or 1) - busy if busy is not None else default
        requested = max(1, min(default, round(free)))
    torch.set_num_threads(requested)
    return requested


def resolve_device(name: str) -> torch.device:
    """``torch.device(name)``, checked to be usable on this machine (one tiny allocation).

    Raises:
        ValueError: not a device name, or a device this build or machine does not have.
    """
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(
            f"device {name!r} is not a torch device ({err}); expected e.g. 'cpu' or 'cuda:0'."
        ) from None
    try:
        torch.empty(1, device=device)
    except Exception as err:  # AssertionError (a CPU build), RuntimeError (no such device)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"device {name!r} cannot be used on this machine: {first}.") from None
    return device


class Trainer:
    """Base class of the training pipelines (SDEC-SAC, Algorithm 1).

    Args:
        config (TrainConfig): the run's configuration.
        run_dir (str or Path): the run folder (created; refused if it holds another run).
        resume (bool, optional): continue the run in ``run_dir`` from its checkpoint.
        overwrite (bool, optional): replace the sdec-trl run in ``run_dir`` (only the files a
            run writes are removed; a folder that is not a run of this library is refused).
        progress (bool, optional): show a tqdm progress bar. Defaults to True.
        system (ControlSystem, optional): a user's system to train on instead of the one
            ``config.system`` names (whose name it must carry); it brings its own noise, so
            ``config.sigma`` and ``config.terminate`` must keep their defaults. A run trained
            this way can be evaluated from Python only; give ``config.system`` as
            ``"package.module:attribute"`` instead and ``sdec-trl eval RUN`` and ``--resume``
            find the system again.
    """

    config_class: type[TrainConfig] = TrainConfig

    def __init__(
        self,
        config: TrainConfig,
        run_dir: str | Path,
        *,
        resume: bool = False,
        overwrite: bool = False,
        progress: bool = True,
        system: ControlSystem | None = None,
    ) -> None:
        if not isinstance(config, self.config_class):
            raise ValueError(
                f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config).__name__}."
            )
        if getattr(config, "restarts", 1) > 1:
            raise ValueError(
                f"config.restarts={config.restarts}: {type(self).__name__} trains one run; train "
                "the restarts with sdec_trl.training.make_trainer(config, run_dir) (a "
                "RestartsTrainer), or set restarts=1."
            )
        if system is None:
            if not is_system_spec(config.system):
                raise ValueError(
                    f"unknown system {config.system!r}; expected one of {sorted(SYSTEMS)}, a "
                    "user's system as 'package.module:attribute', or pass the ControlSystem "
                    "itself (system=...)."
                )
        else:
            if not isinstance(system, ControlSystem):
                raise ValueError(f"system must be a ControlSystem, got {type(system).__name__}.")
            if system.name != config.system:
                raise ValueError(
                    f"config.system ({config.system!r}) must be the given system's name ({system.name!r})."
                )
            if config.sigma != 0.0 or config.terminate:
                raise ValueError(
                    "a user's ControlSystem carries its own noise and termination: leave "
                    "config.sigma = 0 and config.terminate = False."
                )
        self.config = config
        self.progress = progress
        self.device = resolve_device(config.device)
        # read-only until everything is built: a launch that fails leaves the folder as it was
        self.run = RunDirectory(run_dir)
        plan = self.run.plan(config, resume=resume, overwrite=overwrite)
        self.threads = resolve_threads(config.threads)
        torch.manual_seed(config.seed)
        if system is None:
            options = {"terminate": True} if config.terminate else {}
            if config.failure_reward is not None:
                options["failure_reward"] = config.failure_reward
            # drone-only options, passed only when set (a user's factory may not take them)
            if config.training_cost != 0.0:
                options["training_cost"] = config.training_cost
            if config.failure_region != "authors":
                options["failure_region"] = config.failure_region
            self.train_system = make_system(config.system, config.sigma, **options)
            self.eval_system = make_system(config.system, config.sigma)
        else:
            self.train_system = self.eval_system = system
        #: the options the training system was made with (None for a user's system)
        self.system_options = options if system is None else None
        self.frames = 0
        self.elapsed = 0.0
        self.eval_seconds = 0.0
        self.last_eval_frames = -1
        self.evaluations: list[dict[str, float]] = []
        self._best_pending = False  # the next checkpoint is also the best-validation one
        self.build()
        if plan.checkpoint is not None:
            self._restore(plan.checkpoint)
            if config.total_steps < self.frames:
                self.close()
                raise ValueError(
                    f"the run in {self.run.path} has trained {self.frames} frames already; "
                    f"total_steps={config.total_steps} is below that. Resume with total_steps "
                    f">= {self.frames} (--steps), or start a new run."
                )
        self.run.commit(config, plan, self.frames)
        self.logger = CSVLogger(LOG_NAME, log_dir=str(self.run.path))

    # ------------------------------------------------------------------ algorithm API
    def build(self) -> None:
        """Creates the environment, modules, loss, optimiser and collector."""
        raise NotImplementedError

    def train_round(self) -> dict[str, float]:
        """Collects one batch, runs the updates; advances ``self.frames``; returns metrics."""
        raise NotImplementedError

    def policy(self):
        """The module the evaluation protocol runs (deterministic mode)."""
        raise NotImplementedError

    @property
    def updates(self) -> int:
        """Optimisation steps so far (SAC: gradient updates; Algorithm 1: NPG iterations)."""
        raise NotImplementedError

    def algo_state_dict(self) -> dict[str, Any]:
        """Everything the algorithm needs to resume exactly."""
        raise NotImplementedError

    def load_algo_state_dict(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    # The collector carries the environments' current step (state, observation, step counter)
    # between batches; with its frame counter, its next trajectory id (stored trajectories keep
    # unique ids, which a SliceSampler relies on) and the environments' generator it is what a
    # resumed run needs to continue the very same episodes. Trainers that collect with
    # ``self.collector`` over ``self.base_env`` (a ControlEnv) put these in their state.
    def collection_state_dict(self) -> dict[str, Any]:
        return {
            "collector": {
                k: v
                for k, v in self.collector.state_dict().items()
                if k in ("frames", "iter", "traj_pool")
            },
            "carrier": self.collector._carrier.clone(),
            "env_rng": self.base_env.rng.get_state(),
        }

    def load_collection_state_dict(self, state: dict[str, Any]) -> None:
        self.collector._frames = state["collector"]["frames"]
        self.collector._iter = state["collector"]["iter"]
        if "traj_pool" in state["collector"]:  # the next trajectory id (checkpoints of 0.4 on)
            self.collector._traj_pool.load_state_dict(state["collector"]["traj_pool"])
        self.collector._carrier.update(state["carrier"].to(self.device), inplace=True)
        self.base_env.rng.set_state(state["env_rng"])

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "config": self.config.to_dict(),
            "frames": self.frames,
            "elapsed": self.elapsed,
            "eval_seconds": self.eval_seconds,
            "last_eval_frames": self.last_eval_frames,
            "evaluations": list(self.evaluations),
            "torch_rng": torch.get_rng_state(),
            "algo": self.algo_state_dict(),
        }

    def _restore(self, state: dict[str, Any]) -> None:
        self.frames = int(state["frames"])
        self.elapsed = float(state["elapsed"])
        self.eval_seconds = float(state.get("eval_seconds", 0.0))
        self.last_eval_frames = int(state["last_eval_frames"])
        self.evaluations = list(state["evaluations"])
        self.load_algo_state_dict(state["algo"])
        torch.set_rng_state(state["torch_rng"])

    def save_checkpoint(self) -> Path:
        """Writes the checkpoint; after an evaluation that beat the best validation return so
        far, first as ``best.pt`` too (a crash between the two leaves a ``best.pt`` that an
        exact resume rewrites with the same state)."""
        state = self.state_dict()
        if self._best_pending:
            self.run.save_best(state)
            self._best_pending = False
        return self.run.save_checkpoint(state)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, seed: int | None = None, policy=None) -> EvaluationResult:
        """The protocol of docs/systems.md on the noise-level system, reward scale 1, from
        the starts of ``seed`` (default: ``config.eval_seed``), of ``policy`` (default: the
        run's evaluated policy, :meth:`policy`)."""
        return evaluate_policy(
            self.policy() if policy is None else policy,
            self.eval_system,
            num_episodes=self.config.eval_episodes,
            seed=self.config.eval_seed if seed is None else seed,
            device=self.device,
        )

    def best_evaluation(self) -> dict[str, float] | None:
        """The evaluation record with the best validation return (None without
        ``validation_seed``, or before the first evaluation); ``best.pt`` holds its state."""
        scored = [e for e in self.evaluations if math.isfinite(e.get("validation_mean", math.nan))]
        return max(scored, key=lambda e: e["validation_mean"]) if scored else None

    def _evaluate_and_log(self) -> EvaluationResult:
        t0 = time.perf_counter()
        validation_seed = self.config.validation_seed
        with self._phase("evaluation"):
            result = self.evaluate()
            validation = None if validation_seed is None else self.evaluate(validation_seed)
        self.eval_seconds += time.perf_counter() - t0
        self.last_eval_frames = self.frames
        record = {
            "frames": self.frames,
            "mean": result.mean,
            "std": result.std,
            "elapsed": self.elapsed,
        }
        if validation is not None:
            best = self.best_evaluation()
            # ties keep the earlier policy; a non-finite validation return never wins (and
            # best_evaluation skips it, so one does not block the later ones either)
            self._best_pending = math.isfinite(validation.mean) and (
                best is None or validation.mean > best["validation_mean"]
            )
            record.update(validation_mean=validation.mean, validation_std=validation.std)
            self.logger.log_scalar("eval/validation_mean", validation.mean, step=self.frames)
            self.logger.log_scalar("eval/validation_std", validation.std, step=self.frames)
        self.evaluations.append(record)
        self.logger.log_scalar("eval/return_mean", result.mean, step=self.frames)
        self.logger.log_scalar("eval/return_std", result.std, step=self.frames)
        self.logger.log_scalar("time/elapsed_s", self.elapsed, step=self.frames)
        return result

    # ------------------------------------------------------------------ driver
    def train(self) -> dict[str, Any]:
        """Trains until ``config.total_steps`` frames; returns a summary.

        Evaluates (and checkpoints) whenever the frame count crosses a multiple of
        ``eval_every``, checkpoints every ``checkpoint_every`` frames, and evaluates and
        checkpoints once more at the end.

        Raises:
            TrainingDivergedError: on a non-finite loss (no checkpoint is written after it).
        """
        cfg = self.config
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=cfg.total_steps,
                initial=min(self.frames, cfg.total_steps),
                unit="frame",
                desc=f"{cfg.algo} {cfg.system}",
                dynamic_ncols=True,
            )
        last_ckpt = self.frames
        try:
            while self.frames < cfg.total_steps:
                before = self.frames
                t0 = time.perf_counter()
                with self._phase("training"):
                    metrics = self.train_round()
                self.elapsed += time.perf_counter() - t0
                for name, value in metrics.items():
                    self.logger.log_scalar(name, value, step=self.frames)
                crossed_eval = self.frames // cfg.eval_every > before // cfg.eval_every
                if crossed_eval:
                    t0 = time.perf_counter()
                    result = self._evaluate_and_log()
                    self.elapsed += time.perf_counter() - t0
                    self.save_checkpoint()
                    last_ckpt = self.frames
                    if bar is not None:
                        bar.set_postfix(eval=f"{result.mean:.1f}", refresh=False)
                elif cfg.checkpoint_every and self.frames - last_ckpt >= cfg.checkpoint_every:
                    self.save_checkpoint()
                    last_ckpt = self.frames
                if bar is not None:
                    bar.update(min(self.frames, cfg.total_steps) - min(before, cfg.total_steps))
            if self.last_eval_frames != self.frames:
                t0 = time.perf_counter()
                self._evaluate_and_log()
                self.elapsed += time.perf_counter() - t0
                self.save_checkpoint()
            elif last_ckpt != self.frames:
                self.save_checkpoint()
        finally:
            if bar is not None:
                bar.close()
            self.close()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        last = self.evaluations[-1] if self.evaluations else {}
        return {
            "run_dir": str(self.run.path),
            "frames": self.frames,
            "elapsed_s": self.elapsed,
            "eval_s": self.eval_seconds,
            "final_return_mean": last.get("mean", math.nan),
            "final_return_std": last.get("std", math.nan),
            "best": self.best_evaluation(),
            "updates": self.updates,
            "evaluations": list(self.evaluations),
        }

    def close(self) -> None:
        """Releases the collector (if any) and its environments (subclasses extend it)."""
        collector = getattr(self, "collector", None)
        if collector is not None and not collector.closed:
            collector.shutdown()

    @contextlib.contextmanager
    def _phase(self, phase: str):
        """Turns a non-finite value met in ``phase`` into one TrainingDivergedError that names
        the frame, the phase, the function and the kept checkpoint."""
        frame = self.frames
        try:
            yield
        except TrainingDivergedError:
            raise
        except NonFiniteError as err:
            raise TrainingDivergedError(
                f"non-finite value during {phase} after frame {frame} (the {err.function}): "
                f"{err} Training stopped and {_kept(self.run)}.",
                function=err.function,
                phase=phase,
                frame=frame,
            ) from None

    @staticmethod
    def check_finite(
        losses: dict[str, torch.Tensor], what: str, frames: int, run: RunDirectory
    ) -> None:
        """Raises :class:`TrainingDivergedError` if any loss is not finite."""
        total = sum(v.detach() for v in losses.values())
        if not bool(torch.isfinite(total)):
            values = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in losses.items())
            raise TrainingDivergedError(
                f"non-finite loss at {what}, frame {frames}, during training ({values}); "
                f"training stopped and {_kept(run)}. Lower the learning rates, the feature "
                "scale or kernel_alpha.",
                function="loss",
                phase="training",
                frame=frames,
            )


def _kept(run: RunDirectory) -> str:
    if run.checkpoint_path.exists():
        return f"the last good checkpoint is kept at {run.checkpoint_path}"
    return "no checkpoint had been written yet"


class RoundsTrainer(Trainer):
    """A trainer that collects in rounds and updates from a replay buffer (SAC, DKUC).

    Its config has :class:`~sdec_trl.training.config.CollectionRounds` (``num_envs``,
    ``steps_per_round``, ``warmup_steps``) and ``updates_per_step``. :meth:`build_collector`
    makes the Collector (uniformly random actions for the warm-up's whole rounds), and
    :meth:`updates_due` turns the frames of a round into a whole number of updates, carrying the
    fraction to the next round; the update count and that fraction are in the checkpoint.
    """

    def build_collector(self, env, policy, postproc=None) -> None:
        cfg = self.config
        # the warm-up covers whole collection rounds (the Collector would round it up anyway)
        self.warmup_frames = cfg.warmup_frames
        self.collector = Collector(
            env,
            policy,
            frames_per_batch=cfg.frames_per_round,
            total_frames=-1,
            init_random_frames=self.warmup_frames,
            device=self.device,
            postproc=postproc,
            auto_register_policy_transforms=False,
        )
        self._batches = iter(self.collector)
        self.num_updates = 0
        self._update_credit = 0.0

    @property
    def updates(self) -> int:
        return self.num_updates

    def updates_due(self, frames: int) -> int:
        """Updates owed for ``frames`` new frames at ``updates_per_step`` (the rest carried)."""
        self._update_credit += self.config.updates_per_step * frames
        n = int(self._update_credit)
        self._update_credit -= n
        return n

    def collection_state_dict(self) -> dict[str, Any]:
        return {
            **super().collection_state_dict(),
            "num_updates": self.num_updates,
            "update_credit": self._update_credit,
        }

    def load_collection_state_dict(self, state: dict[str, Any]) -> None:
        super().load_collection_state_dict(state)
        self.num_updates = int(state["num_updates"])
        self._update_credit = float(state["update_credit"])
