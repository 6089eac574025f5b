"""The benchmark's outputs: ``results.csv``, ``table.md`` (the paper's Table I) and the figures."""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from sdec_trl.benchmark.grid import METHODS, PAPER_TABLE, Trial
from sdec_trl.training.plotting import mean_and_band
from sdec_trl.training.run import read_scalar

__all__ = ["RESULT_FIELDS", "write_figures", "write_results", "write_table"]

#: the columns of ``results.csv``
RESULT_FIELDS = (
    "system",
    "sigma",
    "method",
    "seed",
    "status",
    "final_mean",
    "final_std",
    "best_mean",
    "best_std",
    "selected_mean",
    "selected_std",
    "selected_frames",
    "frames",
    "wall_s",
    "updates_per_s",
    "settings",
    "run_dir",
    "error",
)
_LABELS = {
    "sdec-rff": "SDEC (random features)",
    "sdec-nystrom": "SDEC (Nystrom)",
    "sac": "SAC (MLP critic)",
    "npg": "Algorithm 1 (LSPE + NPG)",
    "dkuc": "Deep Koopman + MPC (DKUC)",
    "lqr": "LQR",
    "ilqr": "iLQR (open loop)",
    "ilqr-mpc": "iLQR-MPC",
    "energy": "Energy-based",
    "cem-mpc": "CEM-MPC (true model)",
    "dp": "Dynamic programming (optimum)",
}
_SYSTEM_LABELS = {
    "pendulum": "Pendulum",
    "pendubot": "Pendubot",
    "quadrotor2d": "2D drone",
    "cartpole": "Cart-pole",
}


def write_results(records: list[dict[str, Any]], path: str | Path) -> Path:
    """One row per trial (:data:`RESULT_FIELDS`)."""
    path = Path(path)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=RESULT_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for r in records:
            writer.writerow({**r, "settings": r.get("settings", {}), "error": r.get("error", "")})
    return path


def _cell(records) -> str:
    done = [r for r in records if r["status"] == "done"]
    pending = sum(r["status"] == "pending" for r in records)
    failed = len(records) - len(done) - pending
    if not done:
        return ("failed" if failed else "pending") if records else ""
    # runs with a validation_seed report the checkpoint chosen on their validation starts
    chosen = all(r.get("selected_mean") is not None for r in done)
    key = "selected" if chosen else "final"
    mean = np.mean([r[f"{key}_mean"] for r in done])
    std = np.mean([r[f"{key}_std"] for r in done])
    digits = 3 if abs(mean) < 10 else 1
    text = f"{mean:.{digits}f} +- {std:.{digits}f}"
    notes = ["chosen on validation starts"] if chosen else []
    notes += [f"{n} {what}" for n, what in ((failed, "failed"), (pending, "pending")) if n]
    return text + (f" ({', '.join(notes)})" if notes else "")


def write_table(records: list[dict[str, Any]], trials: list[Trial], path: str | Path) -> Path:
    """Table I's layout: a row per method, a column per (system, sigma) of the ``table``
    study; each cell the mean over seeds of the evaluation's mean +- std, the paper's number
    under it (where the paper has one)."""
    cells: dict[tuple, list] = defaultdict(list)
    for trial, record in zip(trials, records):
        if "table" in trial.studies:
            cells[(trial.method, trial.system, trial.sigma)].append(record)
    order = list(_SYSTEM_LABELS)
    columns = sorted(
        {(s, g) for (_, s, g) in cells},
        key=lambda c: (order.index(c[0]) if c[0] in order else len(order), c[0], c[1]),
    )
    methods = [m for m in METHODS if any(k[0] == m for k in cells)]
    head = ["method"] + [f"{_SYSTEM_LABELS.get(s, s)} sigma={g:g}" for s, g in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method in methods:
        row = [_LABELS.get(method, method)]
        for system, sigma in columns:
            ours = _cell(cells.get((method, system, sigma), [])) or "n/a"
            paper = PAPER_TABLE.get((method, system, sigma))
            row.append(f"{ours}<br>(paper: {paper})" if paper else ours)
        lines.append("| " + " | ".join(row) + " |")
    seeds = sorted({t.seed for t in trials if t.trained and "table" in t.studies})
    episodes = sorted({t.eval_episodes for t in trials})
    lines += [
        "",
        f"Each cell: the final evaluation ({', '.join(map(str, episodes))} fixed-seed episodes, "
        f"deterministic policy) as mean +- std over episodes, averaged over training seeds "
        f"{seeds} (controllers are deterministic: one run); a cell marked 'chosen on "
        "validation starts' evaluates each run's best.pt, the checkpoint with the best return "
        "on its validation_seed's starts, instead of the last one. 'paper:' is the paper's Table I; "
        "the dynamic-programming row is the optimum on the same starts (2-D-state systems); "
        "n/a: the method does not apply to the system.",
    ]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _curve(run_dir: str) -> tuple[np.ndarray, np.ndarray] | None:
    rows = read_scalar(run_dir, "eval/return_mean")
    if not rows:
        return None
    steps, values = (np.asarray(c, dtype=float) for c in zip(*rows))
    return steps, values


def write_figures(
    records: list[dict[str, Any]], trials: list[Trial], folder: str | Path, trajectory_system: str
) -> list[Path]:
    """The PNG figures: learning curves per setting, the noise sweep, the feature-dimension
    sweep, the alpha sweep and the trajectories (see :func:`sdec_trl.benchmark.run`)."""
    plt = _plt()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    done = [(t, r) for t, r in zip(trials, records) if r["status"] == "done"]
    out: list[Path] = []

    # learning curves, one figure per setting
    settings = sorted({(t.system, t.sigma) for t, _ in done if t.studies & {"table", "noise"}})
    for system, sigma in settings:
        fig, ax = plt.subplots(figsize=(7, 4.2))
        drawn = False
        for method in METHODS:
            rows = [
                (t, r)
                for t, r in done
                if (t.method, t.system, t.sigma) == (method, system, sigma)
                and t.studies & {"table", "noise"}
            ]
            if not rows:
                continue
            if rows[0][0].trained:
                curves = [c for c in (_curve(r["run_dir"]) for _, r in rows) if c is not None]
                if not curves:
                    continue
                grid, mean, lo, hi = mean_and_band(curves)
                (line,) = ax.plot(grid, mean, label=f"{method} ({len(curves)} seeds)")
                if len(curves) > 1:
                    ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.2)
            else:
                ax.axhline(
                    rows[0][1]["final_mean"],
                    ls="--",
                    lw=1,
                    label=method,
                    color=f"C{METHODS.index(method) % 10}",
                )
            drawn = True
        if drawn:
            ax.set_xlabel("environment steps")
            ax.set_ylabel("evaluation return")
            ax.set_title(f"{_SYSTEM_LABELS.get(system, system)}, sigma = {sigma:g}")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, ncol=2)
            fig.tight_layout()
            path = folder / f"curves_{system}_sigma{sigma:g}.png"
            fig.savefig(path, dpi=110)
            out.append(path)
        plt.close(fig)

    def sweep(study, x_of, label_of, xlabel, title, logx=False):
        groups = defaultdict(lambda: defaultdict(list))
        for t, r in done:
            if study in t.studies:
                groups[label_of(t)][x_of(t)].append(r["final_mean"])
        if not groups:
            return
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for label, points in sorted(groups.items()):
            xs = sorted(points)
            means = [float(np.mean(points[x])) for x in xs]
            spread = [float(np.std(points[x])) for x in xs]
            ax.errorbar(xs, means, yerr=spread, marker="o", capsize=3, label=label)
        if logx:
            ax.set_xscale("log", base=2)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("final evaluation return")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = folder / f"{study}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)

    sweep("noise", lambda t: t.sigma, lambda t: t.method, "sigma", "Noise sweep (pendulum)")
    sweep(
        "features",
        lambda t: dict(t.settings)["num_features"],
        lambda t: f"{t.method}, {t.system} sigma={t.sigma:g}",
        "features m",
        "Feature dimension",
        logx=True,
    )
    sweep(
        "alpha",
        lambda t: float(dict(t.settings).get("kernel_alpha", 0.0)),
        lambda t: f"{t.method}, {t.system} sigma={t.sigma:g}",
        "alpha",
        "Alpha sweep",
    )
    path = _trajectories(done, folder, trajectory_system)
    if path is not None:
        out.append(path)
    return out


def _trajectories(done, folder: Path, system_name: str, episodes: int = 5):
    """``episodes`` rollouts of the seed-0 policies of SDEC and SAC on ``system_name``."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from sdec_trl.envs import ControlEnv
    from sdec_trl.training.registry import load_run_policy

    plt = _plt()
    chosen = []
    for method in ("sdec-rff", "sdec-nystrom", "sac"):
        rows = [
            (t, r)
            for t, r in done
            if t.method == method and t.system == system_name and "table" in t.studies
        ]
        if rows:
            t, r = min(rows, key=lambda tr: (tr[0].sigma != 1.0, tr[0].seed))
            chosen.append((method, t, r))
    if not chosen:
        return None
    fig, axes = plt.subplots(1, len(chosen), figsize=(4.2 * len(chosen), 3.8), squeeze=False)
    for ax, (method, trial, record) in zip(axes[0], chosen):
        policy, system, _, _ = load_run_policy(record["run_dir"])
        env = ControlEnv(system, num_envs=episodes, seed=12_345)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            traj = env.rollout(system.horizon, policy, break_when_any_done=False)
        states = traj.get(("next", "state")).numpy()
        for i in system.angle_coordinates or ():  # angles shown wrapped to [-pi, pi)
            states[..., i] = np.remainder(states[..., i] + np.pi, 2 * np.pi) - np.pi
        if system_name == "quadrotor2d":  # the flight in the (px, pz) plane
            for k in range(episodes):
                ax.plot(states[k, :, 0], states[k, :, 2], lw=1)
            ax.plot([0], [0.5], "k*", ms=10)
            ax.set_xlabel("px")
            ax.set_ylabel("pz")
        else:  # the first coordinate over time
            t = np.arange(states.shape[1]) * system.dt
            for k in range(episodes):
                ax.plot(t, states[k, :, 0], lw=1)
            ax.set_xlabel("time (s)")
            ax.set_ylabel("state[0]")
        ax.set_title(f"{method}, sigma={trial.sigma:g}, seed {trial.seed}")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = folder / f"trajectories_{system_name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
