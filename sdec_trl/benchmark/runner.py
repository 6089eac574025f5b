"""Running the benchmark's trials: each an ordinary run folder, scheduled on Ray.

:func:`run_trial` runs one :class:`~sdec_trl.benchmark.grid.Trial` in
``BENCH/runs/<trial name>``: a trained method is a run folder of ``sdec-trl train`` (resumed
from its checkpoint when the folder holds a partial run), a controller writes the
``evaluations.csv`` row of ``sdec-trl eval``; both end by writing ``trial.json`` (atomically),
the mark of a finished trial that a restarted benchmark skips. :func:`run_benchmark` sends the
unfinished trials to Ray (a local instance with one single-threaded worker per core, or the
cluster at ``address``), reports each as it finishes and never lets one failure stop the others.
A trial whose configuration trains restarts sends each restart to a worker of its own
(:func:`run_restart`) and then reads them back (:func:`run_trial`), so its restarts run side by
side instead of one after another.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import torch

from sdec_trl.benchmark.grid import TRAINED_METHODS, Trial

__all__ = [
    "RAY_MISSING",
    "BenchmarkTerminated",
    "run_benchmark",
    "run_restart",
    "run_trial",
    "trial_config",
    "trial_folder",
    "trial_restarts",
]

RAY_MISSING = (
    "sdec-trl benchmark runs its trials on Ray, which is not installed: "
    'pip install "sdec-trl[benchmark]" (or pip install ray).'
)


class BenchmarkTerminated(KeyboardInterrupt):
    """The benchmark received SIGTERM; raised in the driver so its trials are stopped first."""


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM raises :class:`BenchmarkTerminated` in the main thread while the trials run.

    Python's default SIGTERM ends the process without running ``finally`` blocks, which left
    the Ray workers of a killed benchmark running their trials (they are in process groups of
    their own): a restarted benchmark could then start a trial that an orphan was still
    writing. Off the main thread (where signals cannot be handled) nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise BenchmarkTerminated(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def trial_folder(root: str | Path, trial: Trial) -> Path:
    return Path(root) / "runs" / trial.name


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


def run_trial(trial: Trial, root: str | Path) -> dict[str, Any]:
    """Runs (or finishes, or reads back) one trial; returns its result record.

    The record: the trial's fields, ``status`` (``"done"``), ``final_mean`` / ``final_std``
    (the last evaluation), ``best_mean`` / ``best_std`` (the best one on the protocol's own
    starts: a figure to read, not to report), ``selected_mean`` / ``selected_std`` /
    ``selected_frames`` (with a ``validation_seed`` setting: the protocol's return of the
    checkpoint chosen on the validation starts, ``best.pt``; None otherwise), ``frames``,
    ``wall_s`` (this trial's seconds, summed over restarts), ``updates_per_s`` and
    ``run_dir``. Exceptions propagate (see :func:`run_benchmark`).
    """
    folder = trial_folder(root, trial)
    marker = folder / "trial.json"
    if marker.exists():
        return {**json.loads(marker.read_text()), "skipped": True}
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if trial.trained:
        record = _train(trial, folder)
    else:
        record = _control(trial, folder)
    record.update(
        trial.to_dict(),
        status="done",
        run_dir=str(folder),
        wall_s=record.pop("previous_s", 0.0) + time.perf_counter() - t0,
    )
    _write_json(marker, record)
    return {**record, "skipped": False}


def trial_config(trial: Trial):
    """The training configuration of a trained trial: its method's recipe for the trial's
    system and sigma, with the trial's seed and settings, one thread."""
    from sdec_trl.training.recipes import make_config

    algo, defining = TRAINED_METHODS[trial.method]
    return make_config(
        algo,
        system=trial.system,
        sigma=trial.sigma,
        seed=trial.seed,
        threads=1,
        eval_episodes=trial.eval_episodes,
        **{**defining, **trial.options()},
    )


def trial_restarts(trial: Trial) -> int:
    """How many restarts the trial's configuration trains (1 for a controller, and for a
    configuration that cannot be built: its trial then fails with the reason)."""
    if not trial.trained:
        return 1
    try:
        return int(getattr(trial_config(trial), "restarts", 1))
    except Exception:
        return 1


def run_restart(trial: Trial, root: str | Path, index: int) -> dict[str, Any]:
    """Trains (or finishes, or reads back) restart ``index`` of a trained trial with
    restarts, alone (:func:`~sdec_trl.training.restarts.train_restart`), in its trial folder;
    :func:`run_trial` afterwards reads the restarts back and chooses. Returns a record with
    ``status``, ``restart``, ``validation_mean`` (its chosen checkpoint's) and ``wall_s``."""
    from sdec_trl.training.restarts import train_restart

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    summary = train_restart(trial_config(trial), trial_folder(root, trial), index)
    return {
        **trial.to_dict(),
        "status": "done",
        "restart": index,
        "validation_mean": (summary["best"] or {}).get("validation_mean", float("nan")),
        "run_dir": str(trial_folder(root, trial)),
        "wall_s": time.perf_counter() - t0,
        "skipped": False,
    }


def _train(trial: Trial, folder: Path) -> dict[str, Any]:
    from sdec_trl.training.registry import make_trainer

    config = trial_config(trial)
    resume = (folder / "config.json").exists()
    trainer = make_trainer(config, folder, resume=resume, progress=False)
    # the seconds trained before this launch: a resumed run's, or the restarts a folder of
    # restarts already holds (0 for a new run)
    previous = trainer.elapsed
    summary = trainer.train()
    evals = summary["evaluations"]
    best = max(evals, key=lambda e: e["mean"])
    chosen = summary["best"] or {}
    return {
        "final_mean": summary["final_return_mean"],
        "final_std": summary["final_return_std"],
        "best_mean": best["mean"],
        "best_std": best["std"],
        "selected_mean": chosen.get("mean"),
        "selected_std": chosen.get("std"),
        "selected_frames": chosen.get("frames"),
        "frames": summary["frames"],
        "updates_per_s": summary["updates"] / max(summary["elapsed_s"], 1e-9),
        "previous_s": previous,
    }


def _control(trial: Trial, folder: Path) -> dict[str, Any]:
    from sdec_trl.baselines import make_controller
    from sdec_trl.evaluation import evaluate_policy
    from sdec_trl.systems import make_system
    from sdec_trl.training.run import append_evaluation_row

    system = make_system(trial.system, trial.sigma)
    policy = make_controller(trial.method, system, **trial.options())
    result = evaluate_policy(policy, system, num_episodes=trial.eval_episodes)
    folder.mkdir(parents=True, exist_ok=True)
    append_evaluation_row(
        folder / "evaluations.csv",
        {
            "source": f"controller:{trial.method}",
            "system": trial.system,
            "sigma": trial.sigma,
            "episodes": result.num_episodes,
            "mean": result.mean,
            "std": result.std,
            "seconds_per_episode": result.seconds_per_episode,
            "frames": "",
        },
    )
    return {
        "final_mean": result.mean,
        "final_std": result.std,
        "best_mean": result.mean,
        "best_std": result.std,
        "frames": 0,
        "updates_per_s": float("nan"),
    }


def _run_safely(trial: Trial, root: str, restart: int | None = None) -> dict[str, Any]:
    """:func:`run_trial` (or with ``restart``, :func:`run_restart`), with a failure returned
    as a record (``status = "failed"``)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    try:
        return run_trial(trial, root) if restart is None else run_restart(trial, root, restart)
    except BaseException as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        return {
            **trial.to_dict(),
            "status": "failed",
            "error": f"{type(err).__name__}: {first}",
            "traceback": traceback.format_exc(),
            "run_dir": str(trial_folder(root, trial)),
            "wall_s": time.perf_counter() - t0,
            "skipped": False,
            **({} if restart is None else {"restart": restart}),
        }


def _summary_line(record: dict[str, Any]) -> str:
    head = f"{record['system']} sigma={record['sigma']:g} {record['method']} seed={record['seed']}"
    if record.get("restart") is not None:
        head = f"{head} restart {record['restart']}"
        if record["status"] == "done":
            return f"{head}: validation {record['validation_mean']:.2f}, {record['wall_s']:.0f} s"
    if record["status"] == "pending":
        return f"pending {head}"
    if record["status"] != "done":
        return f"FAILED {head}: {record['error']} ({record['run_dir']})"
    how = "skipped (finished before)" if record.get("skipped") else f"{record['wall_s']:.0f} s"
    return f"{head}: {record['final_mean']:.2f} +- {record['final_std']:.2f}, {how}"


def _stop(ray, pending: dict, started_here: bool) -> None:
    """Ends the trials still running (interrupted benchmark), then the local Ray instance.

    The unfinished trials are force-cancelled (their worker processes killed) and awaited, so
    that when the driver exits no worker is still writing a run folder; a killed trial keeps
    its last checkpoint and resumes from it when the benchmark is started again.
    """
    for ref in pending:
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)
    if pending:
        with contextlib.suppress(Exception):
            ray.wait(list(pending), num_returns=len(pending), timeout=30)
    if started_here:
        ray.shutdown()


def run_benchmark(
    trials: list[Trial],
    root: str | Path,
    *,
    address: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    echo=print,
    report_only: bool = False,
) -> list[dict[str, Any]]:
    """Runs every trial on Ray; returns one record per trial, in the trials' order.

    Args:
        trials: the grid (:func:`~sdec_trl.benchmark.grid.build_grid`).
        root: the benchmark folder (trials go to ``root/runs``).
        address (str, optional): an existing Ray cluster (``"auto"``, ``"ray://host:10001"``);
            default: a local instance started here and stopped at the end.
        workers (int, optional): concurrent trials of the local instance (default: the
            machine's cores); each trial runs single-threaded.
        progress (bool): a progress bar over trials with an ETA.
        echo (callable): where the per-trial summary lines go.
        report_only (bool): run nothing; the unfinished trials get ``status = "pending"`` (to
            write the table and figures of a benchmark still running, or stopped).

    Raises:
        RuntimeError: Ray is not installed (the message says how to install it).
    """
    try:
        import ray
    except ImportError:
        raise RuntimeError(RAY_MISSING) from None
    root = Path(root)
    (root / "runs").mkdir(parents=True, exist_ok=True)
    records: dict[int, dict[str, Any]] = {}
    todo = []
    for i, trial in enumerate(trials):
        marker = trial_folder(root, trial) / "trial.json"
        if marker.exists():
            records[i] = {**json.loads(marker.read_text()), "skipped": True}
        else:
            todo.append(i)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(trials), initial=len(records), unit="trial", desc="benchmark")
    say = bar.write if bar is not None else echo
    for i in sorted(records):
        say(_summary_line(records[i]))
    if report_only:
        for i in todo:
            records[i] = {
                **trials[i].to_dict(),
                "status": "pending",
                "error": "not run yet",
                "run_dir": str(trial_folder(root, trials[i])),
                "wall_s": float("nan"),
                "skipped": False,
            }
            say(_summary_line(records[i]))
        todo = []
    if todo:
        started_here = not ray.is_initialized()
        if started_here:
            kwargs = {"address": address} if address else {"num_cpus": workers or os.cpu_count()}
            ray.init(
                **kwargs,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}},
            )
        task = ray.remote(num_cpus=1, max_retries=0)(_run_safely)
        # a trial with restarts is one task per restart, side by side, then the trial's own
        # task, which reads them back and chooses (seconds); any other trial is one task
        pending: dict[Any, tuple[int, int | None]] = {}
        restarts_left: dict[int, int] = {}
        for i in todo:
            count = trial_restarts(trials[i])
            if count > 1:
                restarts_left[i] = count
                for j in range(count):
                    pending[task.remote(trials[i], str(root), j)] = (i, j)
            else:
                pending[task.remote(trials[i], str(root))] = (i, None)
        with contextlib.ExitStack() as stack:
            stack.callback(_stop, ray, pending, started_here)
            stack.enter_context(_sigterm_interrupts())
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                i, restart = pending.pop(ready[0])
                try:
                    record = ray.get(ready[0])
                except Exception as err:  # the worker itself died (killed, out of memory)
                    record = {
                        **trials[i].to_dict(),
                        "status": "failed",
                        "error": f"{type(err).__name__}: {str(err).strip().splitlines()[0]}",
                        "run_dir": str(trial_folder(root, trials[i])),
                        "wall_s": float("nan"),
                        "skipped": False,
                        "restart": restart,
                    }
                if restart is not None:
                    say(_summary_line(record))
                    if i in records:  # the trial failed already (another of its restarts)
                        continue
                    if record["status"] != "done":
                        record = {k: v for k, v in record.items() if k != "restart"}
                        record["error"] = f"restart {restart}: {record['error']}"
                    else:
                        restarts_left[i] -= 1
                        if restarts_left[i]:
                            continue
                        pending[task.remote(trials[i], str(root))] = (i, None)
                        continue
                records[i] = record
                say(_summary_line(record))
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    return [records[i] for i in range(len(trials))]
