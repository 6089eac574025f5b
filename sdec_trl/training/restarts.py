"""Restarts: independent runs of one configuration, the deployed policy chosen on validation starts.

A configuration with ``restarts = K > 1`` trains ``K`` ordinary runs, restart ``j`` with the
seed :func:`restart_seed` ``(seed, j)`` (restart 0 is the run of ``seed`` itself), and deploys
the checkpoint whose validation return is the best over all of them. The choice uses the
validation starts only (``validation_seed``), never the protocol's, which then reports it
without bias; the environment steps spent are ``K * total_steps``.

Why: at the drone's 512 random features one run's outcome depends on its feature draw as much
as on the rest of its seed (benchmarks/RESULTS.md, finding 51: a seed stuck at -4.0 scores
-0.32 with another seed's draw), and a run's validation return tells a stuck run from a good
one (their validation and protocol returns agree within about 0.3 on every run of findings 40
and 50). Training longer does not unstick a run; another draw can.

Layout of ``RUN_DIR`` (besides the marker and ``config.json`` of every run folder)::

    restart_0/ ... restart_{K-1}/   ordinary run folders (``sdec_trl.training.run``), each with
                                    the configuration :func:`restart_config` ``(config, j)``
    restarts.csv                    one row per finished restart: its seed, frames, seconds,
                                    its best validation return and that checkpoint's protocol
                                    return, its last protocol return, and which one is chosen
    best.pt                         the chosen restart's ``best.pt``: the deployed policy
                                    (``sdec-trl eval RUN_DIR`` evaluates it)

:meth:`RestartsTrainer.train` runs the restarts one after another in its process;
:func:`train_restart` trains one of them alone, so that they can run side by side (the
benchmark sends each restart to a Ray worker of its own, then reads them back with a
:class:`RestartsTrainer`). A stopped run resumes where it stopped: finished restarts are read
back, an interrupted one resumes from its checkpoint.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from sdec_trl.training.checkpoint import load_checkpoint_file, save_checkpoint_file
from sdec_trl.training.config import TrainConfig
from sdec_trl.training.run import RunDirectory

__all__ = [
    "RESTARTS_FILE",
    "RestartsTrainer",
    "restart_config",
    "restart_folder",
    "restart_index",
    "restart_seed",
    "train_restart",
]

RESTARTS_FILE = "restarts.csv"
_COLUMNS = (
    "restart",
    "seed",
    "frames",
    "elapsed_s",
    "validation_mean",
    "chosen_frames",
    "chosen_mean",
    "chosen_std",
    "final_mean",
    "final_std",
    "deployed",
)


def restart_seed(seed: int, index: int) -> int:
    """The seed of restart ``index`` of a run of ``seed``: ``seed`` itself for restart 0, a
    31-bit number drawn from ``numpy.random.SeedSequence([seed, index])`` for the others (so
    that the restarts of seed 0 are not the runs of seeds 1, 2, ...).

    Examples:
        >>> restart_seed(0, 0), restart_seed(0, 1), restart_seed(0, 2)
        (0, 1817441348, 993632895)
    """
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}.")
    if index == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0] & 0x7FFFFFFF)


def restart_config(config: TrainConfig, index: int) -> TrainConfig:
    """The configuration of restart ``index``: ``config`` with its seed and one restart."""
    return dataclasses.replace(config, seed=restart_seed(config.seed, index), restarts=1)


def restart_folder(run_dir: str | Path, index: int) -> Path:
    return Path(run_dir) / f"restart_{index}"


def restart_index(config: TrainConfig, seed: int) -> int:
    """Which restart of ``config`` has the seed ``seed``.

    Raises:
        ValueError: none of its ``config.restarts`` restarts has it.
    """
    for index in range(config.restarts):
        if restart_seed(config.seed, index) == seed:
            return index
    raise ValueError(
        f"seed {seed} is not the seed of any of the {config.restarts} restarts of seed "
        f"{config.seed}."
    )


def _restart_trainer(config, run_dir, index, *, overwrite=False, progress=True, system=None):
    """The algorithm's trainer of restart ``index`` in ``run_dir/restart_index``: a restart
    folder already holding a run resumes (its configuration is checked against the
    restart's), unless ``overwrite`` replaces it."""
    from sdec_trl.training.registry import get_algorithm

    folder = RunDirectory(restart_folder(run_dir, index))
    held = folder.path.is_dir() and folder.is_run()
    return get_algorithm(config.algo).trainer_class(
        restart_config(config, index),
        folder.path,
        resume=held and not overwrite,
        overwrite=held and overwrite,
        progress=progress,
        **({} if system is None else {"system": system}),
    )


def train_restart(
    config: TrainConfig, run_dir: str | Path, index: int, *, progress: bool = False, system=None
) -> dict[str, Any]:
    """Trains (or finishes, or reads back) restart ``index`` of the run of ``config`` in
    ``run_dir`` on its own: it writes ``run_dir/restart_index`` and nothing else, so the
    restarts of one run can train at the same time in separate processes (the benchmark sends
    each to a Ray worker of its own); a :class:`RestartsTrainer` on ``run_dir`` then reads
    them back, chooses and writes ``restarts.csv`` and ``best.pt``. The restart is the same
    run as the one :meth:`RestartsTrainer.train` trains. Returns the restart's summary.

    Args:
        config (TrainConfig): the run's configuration (``restarts >= 2``).
        run_dir (str or Path): the run's folder.
        index (int): which restart, ``0 <= index < config.restarts``.
        progress (bool, optional): the restart's progress bar.
        system (ControlSystem, optional): a user's system (as for a Trainer).

    Examples:
        >>> import tempfile
        >>> from sdec_trl.training import SACConfig
        >>> config = SACConfig(system="pendulum", total_steps=200, warmup_steps=100,
        ...     num_envs=4, eval_every=200, eval_episodes=2, num_features=16, batch_size=16,
        ...     threads=1, compile=False, validation_seed=5, restarts=2)
        >>> folder = tempfile.mkdtemp()
        >>> alone = [train_restart(config, folder, j)["best"]["validation_mean"] for j in (0, 1)]
        >>> summary = RestartsTrainer(config, folder, progress=False).train()  # reads them back
        >>> [row["validation_mean"] for row in summary["restarts"]] == alone
        True
    """
    if config.restarts < 2:
        raise ValueError(
            f"train_restart needs a configuration with restarts >= 2, got {config.restarts}."
        )
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < config.restarts:
        raise ValueError(
            f"index must be an integer in [0, {config.restarts}) (restarts = "
            f"{config.restarts}), got {index!r}."
        )
    return _restart_trainer(config, run_dir, index, progress=progress, system=system).train()


class RestartsTrainer:
    """Trains ``config.restarts`` independent runs and deploys the best on validation starts.

    It takes the arguments of the algorithm's :class:`~sdec_trl.training.trainer.Trainer` and
    gives what the CLI and the benchmark read of one: :meth:`train` (a summary with the same
    keys, and ``"restarts"``), ``run`` (the folder), ``elapsed`` (seconds trained before).

    Args:
        config (TrainConfig): the configuration, ``restarts >= 2`` and a ``validation_seed``.
        run_dir (str or Path): the folder (see the module docstring for its layout).
        resume (bool, optional): continue the restarts in ``run_dir``.
        overwrite (bool, optional): replace the run in ``run_dir`` (its restarts too).
        progress (bool, optional): each restart's progress bar.
        system (ControlSystem, optional): a user's system (as for a Trainer).

    The summary: ``frames``, ``updates``, ``elapsed_s`` and ``eval_s`` summed over the
    restarts; ``best`` the chosen evaluation record with ``restart`` and ``seed`` added (None if
    no restart has a finite validation return); ``final_return_*`` and ``evaluations`` those
    of the chosen restart; ``restarts`` the rows of ``restarts.csv``.

    Examples:
        >>> import tempfile
        >>> from sdec_trl.training import SACConfig
        >>> config = SACConfig(system="pendulum", total_steps=200, warmup_steps=100,
        ...     num_envs=4, eval_every=200, eval_episodes=2, num_features=16, batch_size=16,
        ...     threads=1, compile=False, validation_seed=5, restarts=2)
        >>> summary = RestartsTrainer(config, tempfile.mkdtemp(), progress=False).train()
        >>> summary["frames"], len(summary["restarts"]), summary["best"]["restart"] in (0, 1)
        (400, 2, True)
    """

    def __init__(
        self,
        config: TrainConfig,
        run_dir: str | Path,
        *,
        resume: bool = False,
        overwrite: bool = False,
        progress: bool = True,
        system=None,
    ) -> None:
        from sdec_trl.training.registry import get_algorithm

        if config.restarts < 2:
            raise ValueError(
                f"RestartsTrainer needs restarts >= 2, got {config.restarts} (one run: the "
                "algorithm's own trainer)."
            )
        self.config = config
        self.algorithm = get_algorithm(config.algo)
        self.progress = progress
        self.system = system
        self.overwrite = overwrite
        self.run = RunDirectory(run_dir)
        plan = self.run.plan(config, resume=resume, overwrite=overwrite)
        if plan.checkpoint is not None:
            raise ValueError(
                f"{self.run.path} holds a single run (a checkpoint.pt of its own), not "
                "restarts: give the restarts a folder of their own."
            )
        #: seconds the restarts in the folder had trained before this launch
        self.elapsed = (
            0.0 if overwrite else sum(self._logged_elapsed(j) for j in range(config.restarts))
        )
        # restart 0 is built now: a configuration that cannot train fails here, before the
        # folder is written
        self._first = self._trainer(0)
        if plan.mode == "overwrite":
            self._clear_restarts()
        self.run.commit(config, plan)

    # ------------------------------------------------------------------ restarts
    def _trainer(self, index: int):
        return _restart_trainer(
            self.config,
            self.run.path,
            index,
            overwrite=self.overwrite,
            progress=self.progress,
            system=self.system,
        )

    def _logged_elapsed(self, index: int) -> float:
        """The seconds restart ``index`` had trained at its checkpoint (0 without one)."""
        checkpoint = RunDirectory(restart_folder(self.run.path, index)).checkpoint_path
        return float(load_checkpoint_file(checkpoint)["elapsed"]) if checkpoint.exists() else 0.0

    def _clear_restarts(self) -> None:
        """Removes the restart folders an overwritten run left beyond this one's count."""
        for folder in sorted(self.run.path.glob("restart_*")):
            try:
                index = int(folder.name.removeprefix("restart_"))
            except ValueError:
                continue
            sub = RunDirectory(folder)
            if index >= self.config.restarts and folder.is_dir() and sub.is_run():
                sub.clear()
                if not any(folder.iterdir()):
                    folder.rmdir()
        (self.run.path / RESTARTS_FILE).unlink(missing_ok=True)

    def train(self) -> dict[str, Any]:
        """Trains (or reads back) every restart, then writes the choice; returns the summary."""
        summaries = []
        for index in range(self.config.restarts):
            trainer = self._first if index == 0 else self._trainer(index)
            self._first = None
            summaries.append(trainer.train())
            self._write_choice(summaries)
        return self._summary(summaries)

    def _chosen(self, summaries: list[dict[str, Any]]) -> int | None:
        scored = [
            (s["best"]["validation_mean"], -i)
            for i, s in enumerate(summaries)
            if s["best"] is not None and math.isfinite(s["best"]["validation_mean"])
        ]
        return -max(scored)[1] if scored else None  # ties: the earlier restart

    def _rows(self, summaries: list[dict[str, Any]]) -> list[dict[str, Any]]:
        chosen = self._chosen(summaries)
        rows = []
        for index, s in enumerate(summaries):
            best = s["best"] or {}
            rows.append(
                {
                    "restart": index,
                    "seed": restart_seed(self.config.seed, index),
                    "frames": s["frames"],
                    "elapsed_s": s["elapsed_s"],
                    "validation_mean": best.get("validation_mean", math.nan),
                    "chosen_frames": best.get("frames", ""),
                    "chosen_mean": best.get("mean", math.nan),
                    "chosen_std": best.get("std", math.nan),
                    "final_mean": s["final_return_mean"],
                    "final_std": s["final_return_std"],
                    "deployed": index == chosen,
                }
            )
        return rows

    def _write_choice(self, summaries: list[dict[str, Any]]) -> None:
        """``restarts.csv`` and ``best.pt`` for the restarts finished so far (atomically)."""
        path = self.run.path / RESTARTS_FILE
        tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=_COLUMNS)
            writer.writeheader()
            writer.writerows(self._rows(summaries))
        os.replace(tmp, path)
        chosen = self._chosen(summaries)
        if chosen is not None:
            best = RunDirectory(restart_folder(self.run.path, chosen)).best_path
            save_checkpoint_file(load_checkpoint_file(best), self.run.best_path)

    def _summary(self, summaries: list[dict[str, Any]]) -> dict[str, Any]:
        chosen = self._chosen(summaries)
        deployed = summaries[0 if chosen is None else chosen]
        best = None
        if chosen is not None:
            best = {
                **deployed["best"],
                "restart": chosen,
                "seed": restart_seed(self.config.seed, chosen),
            }
        return {
            "run_dir": str(self.run.path),
            "frames": sum(s["frames"] for s in summaries),
            "elapsed_s": sum(s["elapsed_s"] for s in summaries),
            "eval_s": sum(s["eval_s"] for s in summaries),
            "final_return_mean": deployed["final_return_mean"],
            "final_return_std": deployed["final_return_std"],
            "best": best,
            "updates": sum(s["updates"] for s in summaries),
            "evaluations": list(deployed["evaluations"]),
            "restarts": self._rows(summaries),
        }

    def close(self) -> None:
        if self._first is not None:
            self._first.close()
            self._first = None
