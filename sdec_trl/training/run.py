"""A run folder: its config, its atomic checkpoint and its CSV logs.

Layout of ``RUN_DIR``::

    config.json             the run's configuration (plain JSON of a TrainConfig)
    checkpoint.pt           the latest checkpoint, written atomically (write, fsync, rename)
    logs/scalars/NAME.csv   TorchRL CSVLogger scalars, ``step,value`` lines
    evaluations.csv         one row per ``sdec-trl eval`` of the saved policy
"""

from __future__ import annotations

import csv
import os
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from sdec_trl.training.config import TrainConfig, load_config

__all__ = ["RunDirectory", "append_evaluation_row", "read_scalar"]

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
LOG_NAME = "logs"
EVALUATIONS_FILE = "evaluations.csv"


class RunDirectory:
    """The folder of one training run.

    Args:
        path: the folder.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT_FILE

    @property
    def scalars_path(self) -> Path:
        return self.path / LOG_NAME / "scalars"

    def holds_run(self) -> bool:
        return self.config_path.exists() or self.checkpoint_path.exists()

    @classmethod
    def prepare(
        cls, path: str | Path, config: TrainConfig, *, resume: bool, overwrite: bool
    ) -> tuple[RunDirectory, dict[str, Any] | None]:
        """Creates, checks or clears the folder; returns it and the checkpoint to resume from.

        Raises:
            ValueError: when the folder holds a run and neither ``resume`` nor ``overwrite`` is
                set, when both are set, when resuming a folder without a checkpoint, or when the
                checkpoint was made with a different configuration.
        """
        if resume and overwrite:
            raise ValueError("resume and overwrite are mutually exclusive.")
        run = cls(path)
        if run.path.exists() and not run.path.is_dir():
            raise ValueError(f"the output path {run.path} exists and is not a folder.")
        checkpoint = None
        if resume:
            if not run.checkpoint_path.exists():
                raise ValueError(f"cannot resume: {run.checkpoint_path} does not exist.")
            checkpoint = run.load_checkpoint()
            stored = checkpoint["config"]
            differences = stored.differences(config)
            if differences:
                listed = "; ".join(
                    f"{k}: {a!r} (checkpoint) vs {b!r} (requested)"
                    for k, (a, b) in differences.items()
                )
                raise ValueError(
                    f"the checkpoint in {run.path} comes from another configuration ({listed}). "
                    "Resume with the same settings (only total_steps, eval_every, "
                    "checkpoint_every and threads may change) or use another folder."
                )
        elif run.holds_run():
            if not overwrite:
                try:
                    other = load_config(run.config_path)
                    what = f"a {other.algo} run on {other.system!r} (sigma={other.sigma}, seed={other.seed})"
                except (OSError, ValueError, KeyError):
                    what = "a run"
                raise ValueError(
                    f"the output folder {run.path} already holds {what}; pass resume=True "
                    "(--resume) to continue it or overwrite=True (--overwrite) to replace it."
                )
            shutil.rmtree(run.path)
        run.path.mkdir(parents=True, exist_ok=True)
        config.save(run.config_path)
        return run, checkpoint

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, state: dict[str, Any]) -> Path:
        """Writes ``state`` atomically: a crash leaves the previous checkpoint intact."""
        tmp = self.checkpoint_path.with_suffix(f".tmp{os.getpid()}")
        with open(tmp, "wb") as fh:
            torch.save(state, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.checkpoint_path)
        return self.checkpoint_path

    def load_checkpoint(self, path: str | Path | None = None) -> dict[str, Any]:
        """Reads a checkpoint (this folder's by default); its config is rebuilt as a dataclass."""
        path = self.checkpoint_path if path is None else Path(path)
        if not path.exists():
            raise ValueError(f"no checkpoint at {path}.")
        state = torch.load(path, map_location="cpu", weights_only=False)
        if not isinstance(state, dict) or "config" not in state:
            raise ValueError(f"{path} is not a sdec-trl checkpoint.")
        from sdec_trl.training.config import config_from_dict

        state["config"] = config_from_dict(state["config"])
        return state

    # ------------------------------------------------------------------ logs
    def truncate_logs(self, last_step: int) -> None:
        """Drops logged rows after ``last_step`` (written after the checkpoint being resumed)."""
        if not self.scalars_path.exists():
            return
        for file in self.scalars_path.glob("*.csv"):
            rows = [r for r in _read_rows(file) if r[0] <= last_step]
            file.write_text("".join(f"{_fmt_step(s)},{v!r}\n" for s, v in rows))


def _fmt_step(step: float) -> str:
    return str(int(step)) if float(step).is_integer() else str(step)


def _read_rows(file: Path) -> list[tuple[float, float]]:
    rows = []
    for line in file.read_text().splitlines():
        if not line.strip():
            continue
        step, value = line.split(",")[:2]
        rows.append((float(step), float(value)))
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
