"""``sdec-trl benchmark``: the paper's Table I and figures in one resumable command, on Ray.

:func:`run` builds the grid of a scale (:func:`~sdec_trl.benchmark.grid.build_grid`: every
system x noise level x method x seed of the table, plus the noise, feature-dimension and alpha
sweeps), runs the unfinished trials on Ray (:func:`~sdec_trl.benchmark.runner.run_benchmark`:
each an ordinary run folder under ``OUT/runs``), then writes ``OUT/results.csv``,
``OUT/table.md`` and the figures in ``OUT/figures``. Started again with the same arguments it
skips the finished trials and resumes the partial ones from their checkpoints.

Ray is an optional dependency: ``pip install "sdec-trl[benchmark]"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sdec_trl.benchmark.grid import (
    METHODS,
    PAPER_TABLE,
    SCALES,
    Scale,
    Trial,
    build_grid,
)
from sdec_trl.benchmark.report import write_figures, write_results, write_table
from sdec_trl.benchmark.runner import RAY_MISSING, BenchmarkTerminated, run_benchmark, run_trial

__all__ = [
    "METHODS",
    "PAPER_TABLE",
    "RAY_MISSING",
    "SCALES",
    "BenchmarkTerminated",
    "Scale",
    "Trial",
    "build_grid",
    "run",
    "run_benchmark",
    "run_trial",
]


def run(
    out: str | Path,
    scale: str = "smoke",
    *,
    address: str | None = None,
    workers: int | None = None,
    figures: bool = True,
    progress: bool = True,
    echo=print,
    report_only: bool = False,
    **grid: Any,
) -> dict[str, Any]:
    """Runs a benchmark into the folder ``out``.

    Args:
        out: the benchmark folder.
        scale: ``"smoke"`` (minutes on 2 cores), ``"quick"`` (an hour or more) or ``"paper"``.
        address, workers: see :func:`~sdec_trl.benchmark.runner.run_benchmark`.
        figures: write the PNG figures.
        progress, echo: the progress bar and where the per-trial lines go.
        report_only: run nothing, write the outputs of the finished trials (the others are
            ``pending``).
        **grid: ``systems``, ``sigmas``, ``seeds``, ``methods``, ``studies``, ``overrides`` of
            :func:`~sdec_trl.benchmark.grid.build_grid`.

    Returns:
        ``{"trials", "records", "failed", "results", "table", "figures"}``: the trials, their
        records, the failed records, and the paths written.
    """
    trials = build_grid(scale, **grid)
    out = Path(out)
    records = run_benchmark(
        trials,
        out,
        address=address,
        workers=workers,
        progress=progress,
        echo=echo,
        report_only=report_only,
    )
    results = write_results(records, out / "results.csv")
    table = write_table(records, trials, out / "table.md")
    paths = []
    if figures:
        paths = write_figures(records, trials, out / "figures", SCALES[scale].trajectory_system)
    failed = [r for r in records if r["status"] == "failed"]
    return {
        "trials": trials,
        "records": records,
        "failed": failed,
        "results": results,
        "table": table,
        "figures": paths,
    }
