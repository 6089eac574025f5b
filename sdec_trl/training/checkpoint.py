"""The checkpoint file format: plain tensors and Python literals, loaded with ``weights_only=True``.

A checkpoint is a ``torch.save`` of nested dicts, lists and tuples of tensors, numbers, strings,
booleans and ``None``: what ``torch.load(..., weights_only=True)`` reads without running any
code from the file. Whatever TorchRL state is not of that kind is converted on the way out and
rebuilt on the way in:

- a ``TensorDict`` becomes ``{"__tensordict__": {nested plain dict}, "batch_size": [...]}``
  (:func:`to_plain` / :func:`from_plain`);
- a replay buffer is stored as the rows it holds, not its preallocated storage
  (:func:`replay_buffer_state` / :func:`load_replay_buffer_state`), so a 10,000-frame run's
  checkpoint takes a few MB, not the 1M-slot capacity.

Files of format 1 (sdec-trl 0.1, pickled TensorDicts) are refused with a message: reading them
means unpickling, which can run arbitrary code. :func:`upgrade_checkpoint` converts such a
file once, for a user who trusts it (``sdec-trl upgrade-checkpoint PATH --trust``).
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "from_plain",
    "load_checkpoint_file",
    "load_replay_buffer_state",
    "replay_buffer_state",
    "save_checkpoint_file",
    "to_plain",
    "upgrade_checkpoint",
]

#: Version of the checkpoint layout written by this module (1: sdec-trl 0.1, pickled objects).
FORMAT_VERSION = 2

_TD = "__tensordict__"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: missing, corrupt, unsafe, or of another format."""


# ---------------------------------------------------------------------------- plain state
def to_plain(obj: Any) -> Any:
    """``obj`` with every TensorDict replaced by a plain nested dict (recursively)."""
    if isinstance(obj, TensorDictBase):
        return {
            _TD: {k: to_plain(v) for k, v in obj.items()},
            "batch_size": list(obj.batch_size),
        }
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [to_plain(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(to_plain(v) for v in obj)
    if isinstance(obj, torch.Size):
        return list(obj)
    return obj


def from_plain(obj: Any) -> Any:
    """Inverse of :func:`to_plain`: rebuilds the TensorDicts."""
    if isinstance(obj, dict):
        if _TD in obj and set(obj) == {_TD, "batch_size"}:
            return TensorDict(
                {k: from_plain(v) for k, v in obj[_TD].items()}, batch_size=obj["batch_size"]
            )
        return {k: from_plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_plain(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(from_plain(v) for v in obj)
    return obj


# ---------------------------------------------------------------------------- replay buffer
def replay_buffer_state(buffer) -> dict[str, Any]:
    """What a TorchRL ``ReplayBuffer`` over a ``LazyTensorStorage`` holds: its filled rows
    (in storage order) and the writer's cursor, not the preallocated capacity."""
    storage = buffer._storage
    n = len(storage)
    rows = storage._storage[:n] if n else None
    return {
        "rows": None if rows is None else to_plain(rows.clone()),
        "writer": buffer._writer.state_dict(),
    }


def load_replay_buffer_state(buffer, state: dict[str, Any]) -> None:
    """Restores :func:`replay_buffer_state` into an empty buffer of the same capacity: the rows
    land in the same storage slots and the writer continues where it stopped."""
    if len(buffer) != 0:
        raise ValueError("load_replay_buffer_state needs an empty replay buffer.")
    if state["rows"] is not None:
        rows = from_plain(state["rows"])
        if rows.numel() > buffer._storage.max_size:
            raise CheckpointError(
                f"the checkpoint's replay buffer holds {rows.numel()} rows, more than this "
                f"run's capacity ({buffer._storage.max_size})."
            )
        buffer.extend(rows)
    buffer._writer.load_state_dict(state["writer"])


# ---------------------------------------------------------------------------- files
def save_checkpoint_file(state: dict[str, Any], path: str | Path) -> Path:
    """Writes ``state`` (made plain) atomically: to ``PATH.tmp<pid>``, fsync, then rename over
    ``path``. A crash at any point leaves the previous file intact (and at worst a temporary,
    which :func:`remove_stale_temporaries` deletes on the next start)."""
    path = Path(path)
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}")
    plain = {**to_plain(state), "format": FORMAT_VERSION}
    with open(tmp, "wb") as fh:
        torch.save(plain, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def remove_stale_temporaries(path: str | Path) -> list[Path]:
    """Deletes ``PATH.tmp<pid>`` files left by an interrupted :func:`save_checkpoint_file` whose
    writer is no longer alive; returns what was removed."""
    path = Path(path)
    removed = []
    for tmp in path.parent.glob(f"{path.stem}.tmp*"):
        pid = tmp.name[len(f"{path.stem}.tmp") :]
        if pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)):
            continue
        tmp.unlink(missing_ok=True)
        removed.append(tmp)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def load_checkpoint_file(path: str | Path) -> dict[str, Any]:
    """Reads a checkpoint with ``torch.load(weights_only=True)``: no code from the file runs.

    Raises:
        CheckpointError: the file is missing, empty, truncated or not a checkpoint, is of the
            pickled format 1 (with how to convert it), or of an unknown format.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}.")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a usable checkpoint.")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        if zipfile.is_zipfile(path):  # torch.save's format, holding objects not allowed
            raise CheckpointError(
                f"{path} holds pickled Python objects, which cannot be loaded safely (loading "
                "could run any code the file contains). If it is a checkpoint of sdec-trl 0.1 "
                "that you wrote yourself and trust, convert it once with `sdec-trl "
                f"upgrade-checkpoint {path} --trust`; otherwise delete it."
            ) from None
        raise CheckpointError(
            f"{path} is not a readable checkpoint: it is truncated, corrupt or another kind of "
            "file (not torch.save's format)."
        ) from None
    except Exception as err:  # torch's reader fails in many ways on a damaged file
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path} is not a readable checkpoint: it is truncated, corrupt or another kind of "
            f"file ({first})."
        ) from None
    if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
        raise CheckpointError(f"{path} is not a sdec-trl checkpoint.")
    version = state.get("format", 1)
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format {version!r}; this sdec-trl reads format "
            f"{FORMAT_VERSION}."
        )
    return from_plain(state)


def upgrade_checkpoint(path: str | Path, *, trust: bool = False) -> Path:
    """Converts a format-1 checkpoint (sdec-trl 0.1, pickled) to the safe format, in place.

    Reading the old file unpickles it, which runs whatever code it contains: only do this for
    a file you wrote yourself. The replay buffer is trimmed to the rows it holds.

    Args:
        path: the checkpoint file.
        trust: must be ``True``: the explicit statement that the file is trusted.

    Returns:
        The path of the rewritten checkpoint.
    """
    if trust is not True:
        raise ValueError(
            "upgrade_checkpoint unpickles the file, which can run arbitrary code: pass "
            "trust=True (--trust) only for a checkpoint you wrote yourself."
        )
    path = Path(path)
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or "config" not in state:
        raise CheckpointError(f"{path} is not a sdec-trl checkpoint.")
    config = state["config"]
    state["config"] = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    rb = state.get("algo", {}).get("replay_buffer")
    if isinstance(rb, dict) and "_storage" in rb:
        state["algo"]["replay_buffer"] = _old_buffer_state(rb)
    state.pop("version", None)
    return save_checkpoint_file(state, path)


def _old_buffer_state(rb: dict[str, Any]) -> dict[str, Any]:
    """A format-1 replay-buffer ``state_dict`` (flat ``a.b`` keys over the full capacity) as
    :func:`replay_buffer_state` would have written it."""
    storage = rb["_storage"]
    n = int(storage["_len"])
    flat = {
        k: v[:n].clone()
        for k, v in storage["_storage"].items()
        if isinstance(v, torch.Tensor) and not k.startswith("__")
    }
    rows = TensorDict({}, batch_size=[n])
    for key, value in flat.items():
        rows.set(tuple(key.split(".")), value)
    return {"rows": to_plain(rows) if n else None, "writer": dict(rb.get("_writer", {}))}
