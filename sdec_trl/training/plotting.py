"""Learning curves of one or more runs: mean and spread over seeds, to a PNG."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sdec_trl.training.config import load_config
from sdec_trl.training.run import RunDirectory, read_scalar

__all__ = ["group_runs", "mean_and_band", "plot_runs"]


def _label(config) -> str:
    kind = getattr(config, "features", "")
    return f"{config.algo} {kind} {config.system} sigma={config.sigma:g}".replace("  ", " ")


def group_runs(run_dirs: Sequence[str | Path], metric: str = "eval/return_mean") -> dict:
    """``label -> [(steps, values, seed), ...]``: runs that differ only by seed share a label;
    a folder of restarts (``restarts > 1``) counts as its restarts' runs."""
    from sdec_trl.training.restarts import restart_folder

    groups: dict[str, list[tuple[np.ndarray, np.ndarray, int]]] = defaultdict(list)
    queue = list(run_dirs)
    while queue:
        run_dir = queue.pop(0)
        run = RunDirectory(run_dir)
        if not run.config_path.exists():
            raise ValueError(f"{run_dir} is not a run folder (no config.json).")
        config = load_config(run.config_path)
        if config.restarts > 1:
            found = [restart_folder(run_dir, j) for j in range(config.restarts)]
            found = [f for f in found if (f / "config.json").exists()]
            if not found:
                raise ValueError(f"{run_dir} has no restart trained yet.")
            queue[:0] = found
            continue
        rows = read_scalar(run_dir, metric)
        if not rows:
            raise ValueError(f"{run_dir} has no {metric!r} log yet.")
        steps, values = (np.asarray(c, dtype=float) for c in zip(*rows))
        groups[_label(config)].append((steps, values, config.seed))
    return dict(groups)


def _count(curves) -> str:
    """``"3 seeds"``, or ``"2 runs, seeds 0, 0"`` when seeds repeat."""
    seeds = [seed for *_, seed in curves]
    if len(set(seeds)) == len(seeds):
        return f"{len(seeds)} seed{'s' * (len(seeds) > 1)}"
    return f"{len(seeds)} runs, seeds {', '.join(str(x) for x in sorted(seeds))}"


def mean_and_band(curves: Sequence[tuple[np.ndarray, np.ndarray]]):
    """``(grid, mean, lowest, highest)`` of curves ``(steps, values)`` interpolated on the union
    of their steps, over the range all of them cover."""
    grid = np.unique(np.concatenate([s for s, _ in curves]))
    lo, hi = max(s[0] for s, _ in curves), min(s[-1] for s, _ in curves)
    grid = grid[(grid >= lo) & (grid <= hi)]
    stacked = np.stack([np.interp(grid, s, v) for s, v in curves])
    return grid, stacked.mean(0), stacked.min(0), stacked.max(0)


def plot_runs(
    run_dirs: Sequence[str | Path],
    out: str | Path,
    *,
    metric: str = "eval/return_mean",
    title: str | None = None,
) -> Path:
    """Plots ``metric`` against environment steps: per group, the mean over seeds and a band
    between the lowest and highest seed (interpolated on the union of evaluation steps).

    Returns:
        The path of the written file (``.png`` is appended to an ``out`` without a suffix).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = group_runs(run_dirs, metric)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for label, curves in sorted(groups.items()):
        grid, mean, lo, hi = mean_and_band([(s, v) for s, v, _ in curves])
        (line,) = ax.plot(grid, mean, label=f"{label} ({_count(curves)})")
        if len(curves) > 1:
            ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (50 episodes)" if metric == "eval/return_mean" else metric)
    ax.set_title(title or "sdec-trl learning curves")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    if not out.suffix:
        out = out.with_name(out.name + ".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
