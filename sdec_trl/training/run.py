"""A run folder: its marker, its config, its atomic checkpoint and its CSV logs.

Layout of ``RUN_DIR`` (everything a run writes; nothing else in the folder is ever touched)::

    .sdec-trl-run           the marker that makes the folder recognisable as a sdec-trl run
    config.json             the run's configuration (plain JSON of a TrainConfig)
    checkpoint.pt           the latest checkpoint, written atomically (write, fsync, rename),
                            loaded with ``weights_only=True`` (sdec_trl.training.checkpoint)
    best.pt                 with ``validation_seed``: the checkpoint of the best validation
                            return so far, written the same way
    logs/scalars/*/NAME.csv TorchRL CSVLogger scalars, ``step,value`` lines
                            (``train/``, ``eval/``, ``time/``, ``lspe/``, ``npg/``)
    evaluations.csv         one row per ``sdec-trl eval`` of the saved policy

A run starts in three steps so that a launch that fails leaves the folder as it found it:
:meth:`RunDirectory.plan` only reads (is the folder ours, free, writable; the checkpoint to
resume from), the trainer then builds everything, and only :meth:`RunDirectory.commit`
writes (clearing what an overwritten run wrote, the marker, config.json, the trimmed logs).
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdec_trl.training.checkpoint import (
    load_checkpoint_file,
    remove_stale_temporaries,
    save_checkpoint_file,
)
from sdec_trl.training.config import TrainConfig, config_from_dict, load_config

__all__ = ["RunDirectory", "RunPlan", "append_evaluation_row", "read_scalar"]

MARKER_FILE = ".sdec-trl-run"
CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
BEST_FILE = "best.pt"
LOG_NAME = "logs"
EVALUATIONS_FILE = "evaluations.csv"
#: Empty folders TorchRL's CSVLogger creates beside ``scalars/``.
_LOGGER_DIRS = ("scalars", "videos", "texts")


@dataclass
class RunPlan:
    """What :meth:`RunDirectory.commit` will do, decided by :meth:`RunDirectory.plan`.

    Attributes:
        mode: ``"new"`` (start in a free folder), ``"overwrite"`` (clear a run of ours, then
            start) or ``"resume"``.
        checkpoint: the checkpoint to resume from (``None``: start from frame 0).
    """

    mode: str
    checkpoint: dict[str, Any] | None = None


class RunDirectory:
    """The folder of one training run.

    Args:
        path: the folder.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @property
    def marker_path(self) -> Path:
        return self.path / MARKER_FILE

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT_FILE

    @property
    def best_path(self) -> Path:
        return self.path / BEST_FILE

    @property
    def logs_path(self) -> Path:
        return self.path / LOG_NAME

    @property
    def scalars_path(self) -> Path:
        return self.logs_path / "scalars"

    def is_run(self) -> bool:
        """Whether the folder is a sdec-trl run: it has the marker, or (runs written before
        the marker) a ``config.json`` that reads as one of this library's configs."""
        if self.marker_path.is_file():
            return True
        if not self.config_path.is_file():
            return False
        try:
            load_config(self.config_path)
        except (OSError, ValueError, TypeError):
            return False
        return True

    def holds_run(self) -> bool:
        """Whether the folder holds any of the files a run writes (ours or not)."""
        return any(
            p.exists() for p in (self.marker_path, self.config_path, self.checkpoint_path)
        ) or (self.scalars_path.exists())

    def describe(self) -> str:
        """``"a sac run on 'pendulum' (sigma=1.0, seed=0)"`` (or ``"a run"``)."""
        try:
            other = load_config(self.config_path)
        except (OSError, ValueError, TypeError):
            return "a run"
        return f"a {other.algo} run on {other.system!r} (sigma={other.sigma}, seed={other.seed})"

    # ------------------------------------------------------------------ starting a run
    def plan(self, config: TrainConfig, *, resume: bool, overwrite: bool) -> RunPlan:
        """Checks the folder for a run with ``config``; reads, never writes.

        Raises:
            ValueError: when both ``resume`` and ``overwrite`` are set; when the path is not a
                folder or cannot be written; when the folder holds files a run writes but is
                not a sdec-trl run (then even ``overwrite`` refuses); when it holds a run and
                neither flag is set; when resuming a folder without a run, or whose run has
                another configuration.
            CheckpointError: when the checkpoint to resume from cannot be read.
        """
        if resume and overwrite:
            raise ValueError("resume and overwrite are mutually exclusive.")
        _check_writable_folder(self.path)
        ours = self.path.is_dir() and self.is_run()
        if self.path.is_dir() and not ours and self.holds_run():
            found = [
                p.name
                for p in (self.config_path, self.checkpoint_path, self.logs_path)
                if p.exists()
            ]
            raise ValueError(
                f"the output folder {self.path} holds {', '.join(found)} but is not a sdec-trl "
                "run folder (no marker, and no config.json of this library); refusing to touch "
                "it, even with --overwrite. Choose another --out."
            )
        if resume:
            if not ours:
                raise ValueError(f"cannot resume: {self.path} holds no sdec-trl run.")
            stored = load_config(self.config_path) if self.config_path.is_file() else None
            checkpoint = None
            if self.checkpoint_path.exists():
                checkpoint = self.load_checkpoint()
                stored = checkpoint["config"]
            if stored is not None:
                _check_same_run(stored, config, self.path)
            return RunPlan("resume", checkpoint)
        if ours:
            if not overwrite:
                raise ValueError(
                    f"the output folder {self.path} already holds {self.describe()}; pass "
                    "resume=True (--resume) to continue it or overwrite=True (--overwrite) to "
                    "replace it."
                )
            return RunPlan("overwrite")
        return RunPlan("new")

    def commit(self, config: TrainConfig, plan: RunPlan, frames: int = 0) -> None:
        """Writes the folder for ``plan``: clears an overwritten run's files, writes the marker
        and ``config.json``, trims the logs to ``frames`` (rows logged after the checkpoint of
        a resumed run), removes stale checkpoint temporaries."""
        if plan.mode == "overwrite":
            self.clear()
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self.marker_path.write_text(
                json.dumps({"library": "sdec-trl", "algo": config.algo}) + "\n"
            )
            config.save(self.config_path)
        except OSError as err:
            raise ValueError(f"cannot write the run folder {self.path}: {err}") from None
        for path in (self.checkpoint_path, self.best_path):
            remove_stale_temporaries(path)
        self.truncate_logs(frames if plan.mode == "resume" else -1)

    def clear(self) -> None:
        """Removes what a run writes (see the module docstring), and nothing else."""
        for p in (self.marker_path, self.config_path, self.checkpoint_path, self.best_path):
            p.unlink(missing_ok=True)
        (self.path / EVALUATIONS_FILE).unlink(missing_ok=True)
        for path in (self.checkpoint_path, self.best_path):
            remove_stale_temporaries(path)
        for file in self.log_files():
            file.unlink()
        if self.logs_path.is_dir():
            # the logger's folders, deepest first, where nothing else lives in them
            dirs = sorted(
                (p for p in self.logs_path.rglob("*") if p.is_dir()),
                key=lambda p: len(p.parts),
                reverse=True,
            )
            for d in [*dirs, self.logs_path]:
                if not any(d.iterdir()):
                    d.rmdir()

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, state: dict[str, Any]) -> Path:
        """Writes ``state`` atomically: a crash leaves the previous checkpoint intact."""
        return save_checkpoint_file(state, self.checkpoint_path)

    def save_best(self, state: dict[str, Any]) -> Path:
        """Writes ``state`` atomically as the best-validation checkpoint (``best.pt``)."""
        return save_checkpoint_file(state, self.best_path)

    def load_checkpoint(self, path: str | Path | None = None) -> dict[str, Any]:
        """Reads a checkpoint (this folder's by default) safely (``weights_only=True``); its
        config is rebuilt as a dataclass.

        Raises:
            CheckpointError: missing, corrupt, unsafe (pickled) or not a sdec-trl checkpoint.
        """
        path = self.checkpoint_path if path is None else Path(path)
        state = load_checkpoint_file(path)
        state["config"] = config_from_dict(state["config"])
        return state

    # ------------------------------------------------------------------ logs
    def log_files(self) -> list[Path]:
        """The CSV files of the run's logger (``logs/scalars/**/*.csv``)."""
        if not self.scalars_path.is_dir():
            return []
        return sorted(self.scalars_path.rglob("*.csv"))

    def truncate_logs(self, last_step: int) -> None:
        """Drops logged rows after ``last_step`` (written after the checkpoint being resumed),
        and a last line a kill cut short; the rows kept are left byte for byte."""
        for file in self.log_files():
            lines = file.read_text().splitlines(keepends=True)
            kept = [ln for ln in lines if _row_step(ln) is not None and _row_step(ln) <= last_step]
            if kept != lines:
                file.write_text("".join(kept))


def _check_same_run(stored: TrainConfig, config: TrainConfig, path: Path) -> None:
    differences = stored.differences(config)
    if differences:
        listed = "; ".join(
            f"{k}: {a!r} (checkpoint) vs {b!r} (requested)" for k, (a, b) in differences.items()
        )
        raise ValueError(
            f"the checkpoint in {path} comes from another configuration ({listed}). "
            "Resume with the same settings (only total_steps, eval_every, "
            "checkpoint_every and threads may change) or use another folder."
        )


def _check_writable_folder(path: Path) -> None:
    """The run folder exists as a writable folder, or can be created below one."""
    if path.exists():
        if not path.is_dir():
            raise ValueError(f"the output path {path} exists and is not a folder.")
        if not os.access(path, os.W_OK | os.X_OK):
            raise ValueError(f"the output folder {path} is not writable.")
        return
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"cannot create the output folder {path}: {parent} is not a folder.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"cannot create the output folder {path}: {parent} is not writable.")


def _row_step(line: str) -> float | None:
    """The step of a complete ``step,value`` line, ``None`` for a partial or malformed one."""
    if not line.endswith("\n"):
        return None
    parts = line.strip().split(",")
    if len(parts) != 2:
        return None
    try:
        float(parts[1])
        return float(parts[0])
    except ValueError:
        return None


def _read_rows(file: Path) -> list[tuple[float, float]]:
    rows = []
    for line in file.read_text().splitlines(keepends=True):
        step = _row_step(line)
        if step is not None:
            rows.append((step, float(line.split(",")[1])))
    return rows


def read_scalar(run_dir: str | Path, name: str) -> list[tuple[float, float]]:
    """The ``(step, value)`` rows a run logged for scalar ``name`` (empty if none)."""
    file = RunDirectory(run_dir).scalars_path / f"{name}.csv"
    return _read_rows(file) if file.exists() else []


def append_evaluation_row(path: str | Path, row: dict[str, Any]) -> Path:
    """Appends one evaluation result to a CSV file with a header (created if absent).

    An existing file keeps its columns: fields it lacks are dropped, missing ones left empty.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    row = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), **row}
    fields = list(row)
    if path.exists() and path.stat().st_size:
        with open(path, newline="") as fh:
            fields = next(csv.reader(fh))
    new = not (path.exists() and path.stat().st_size)
    with open(path, "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore", restval="")
        if new:
            writer.writeheader()
        writer.writerow(row)
    return path
