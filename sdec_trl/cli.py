"""The ``sdec-trl`` command line.

Sub-commands:

- ``sdec-trl train --system pendulum --sigma 1.0 --features rff|nystrom|mlp --num-features 512
  --steps 30000 --seed 0 --out runs/...``: train SDEC-SAC (or its MLP baseline) with a progress
  bar, CSV logs, periodic evaluation and checkpoints (``--resume`` continues a run exactly,
  ``--overwrite`` replaces one);
- ``sdec-trl eval RUN_DIR``: the evaluation protocol (50 fixed-seed episodes, deterministic
  policy) on a saved policy; prints mean and std of the return, appends them to
  ``RUN_DIR/evaluations.csv``;
- ``sdec-trl plot RUN_DIR [RUN_DIR ...]``: learning curves (mean and spread over seeds) to a PNG;
- ``sdec-trl systems`` and ``sdec-trl rollout``: the built-in systems; a random-policy rollout.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import types
import typing
from collections.abc import Sequence
from pathlib import Path

import torch

from sdec_trl.systems import SYSTEMS, make_system

__all__ = ["build_parser", "main"]

# flags with a name of their own (the rest are --field-name of the config dataclass)
_ALIASES = {"total_steps": "--steps", "warmup_steps": "--warmup", "updates_per_step": "--utd"}


def _algorithms() -> dict:
    from sdec_trl.training import ALGORITHMS  # importing the package registers them

    return ALGORITHMS


def _add_config_arguments(parser: argparse.ArgumentParser, config_classes) -> None:
    """One flag per config field (the union over algorithms), defaults left to the dataclass;
    the help text is the field's own documentation (:func:`field_docs`)."""
    from sdec_trl.training.config import field_docs

    docs = {}
    for cls in config_classes:
        docs.update({k: v for k, v in field_docs(cls).items() if k not in docs})
    seen = set()
    for cls in config_classes:
        for f in dataclasses.fields(cls):
            if f.name in seen:
                continue
            seen.add(f.name)
            flag = _ALIASES.get(f.name, "--" + f.name.replace("_", "-"))
            kwargs = {"dest": f.name, "default": argparse.SUPPRESS, **_flag_type(cls, f.name)}
            doc = docs.get(f.name, "").replace("%", "%%")
            kwargs["help"] = f"{doc} (default: {_defaults_help(f.name, config_classes)})"
            parser.add_argument(flag, **kwargs)


def _flag_type(cls, name: str) -> dict:
    """argparse's ``type`` / ``nargs`` / ``action`` for a config field, from its annotation:
    ``bool`` a ``--x / --no-x`` pair, ``tuple[T, ...]`` one or more ``T``, ``T | None`` a
    ``T`` (None is the field's default, not something to type)."""
    hint = typing.get_type_hints(cls)[name]
    if isinstance(hint, types.UnionType):
        (hint,) = (a for a in typing.get_args(hint) if a is not type(None))
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}
    if typing.get_origin(hint) is tuple:
        return {"nargs": "+", "type": typing.get_args(hint)[0]}
    return {"type": hint}


def _defaults_help(name: str, config_classes) -> str:
    """``"15000"`` when every algorithm has the same default, else ``"15000 (sac), 400000 (npg)"``."""
    defaults = [
        (f.default, cls.algo)
        for cls in config_classes
        for f in dataclasses.fields(cls)
        if f.name == name and f.default is not dataclasses.MISSING
    ]
    if len({str(value) for value, _ in defaults}) == 1:
        return str(defaults[0][0])
    return ", ".join(f"{value} ({algo})" for value, algo in defaults)


# ---------------------------------------------------------------------------- train
def _cmd_train(args: argparse.Namespace) -> int:
    algorithm = _algorithms()[args.algo]
    names = {f.name for f in dataclasses.fields(algorithm.config_class)}
    given = {k: v for k, v in vars(args).items() if k in names}
    other = sorted(
        k for k in vars(args) if k not in names and k in _all_config_fields() and k != "algo"
    )
    if other:
        raise ValueError(f"options {other} do not apply to --algo {args.algo}.")
    from sdec_trl.training.recipes import make_config

    config = make_config(args.algo, **given)
    out = args.out or _default_run_dir(config)
    stored = Path(out) / "config.json"
    if args.resume and stored.exists():
        # a run resumes with its own settings (a recipe may have changed since, or the run
        # was made from Python); the flags given still override, and the trainer refuses
        # those that would change the run
        from sdec_trl.training.config import load_config

        run_config = load_config(stored)
        if run_config.algo == args.algo:
            config = dataclasses.replace(run_config, **given)
    from sdec_trl.training.registry import make_trainer

    trainer = make_trainer(
        config, out, resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress
    )
    summary = trainer.train()
    print(
        f"trained {config.algo} on {config.system} (sigma={config.sigma}) for {summary['frames']} "
        f"frames ({summary['updates']} {'iterations' if config.algo == 'npg' else 'updates'}) "
        f"in {summary['elapsed_s']:.1f} s; final evaluation return "
        f"{summary['final_return_mean']:.2f} +- {summary['final_return_std']:.2f}; run folder {out}"
    )
    best = summary.get("best")
    if best is not None:
        which = ""
        if "restart" in best:
            which = f" of restart {best['restart']} of {config.restarts} (seed {best['seed']})"
        print(
            f"best validation return {best['validation_mean']:.2f} (seed "
            f"{config.validation_seed}){which} at {best['frames']} frames, whose evaluation "
            f"return is {best['mean']:.2f} +- {best['std']:.2f}: {trainer.run.best_path} "
            f"(sdec-trl eval {out} --best)"
        )
    return 0


def _all_config_fields() -> set[str]:
    return {f.name for a in _algorithms().values() for f in dataclasses.fields(a.config_class)}


def _default_run_dir(config) -> str:
    kind = getattr(config, "features", None)
    method = config.algo if kind is None else f"{config.algo}_{kind}"
    system = config.system.replace(":", "_").replace(".", "_")
    return f"runs/{method}_{system}_sigma{config.sigma:g}_seed{config.seed}"


# ---------------------------------------------------------------------------- eval
def _cmd_eval(args: argparse.Namespace) -> int:
    from sdec_trl.evaluation import evaluate_policy
    from sdec_trl.training import append_evaluation_row

    if (args.run_dir is None) == (args.controller is None):
        raise ValueError("give either RUN_DIR (a trained policy) or --controller NAME.")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}.")
        torch.set_num_threads(args.threads)
    if args.run_dir is not None:
        from sdec_trl.training.registry import load_run_policy

        checkpoint = args.checkpoint
        if args.best:
            if checkpoint is not None:
                raise ValueError("give --best or --checkpoint, not both.")
            from sdec_trl.training.run import RunDirectory

            checkpoint = RunDirectory(args.run_dir).best_path
            if not checkpoint.exists():
                raise ValueError(
                    f"{args.run_dir} has no best.pt: it is written by runs trained with "
                    "--validation-seed."
                )
        policy, system, config, frames = load_run_policy(args.run_dir, checkpoint)
        sigma = config.sigma if args.sigma is None else args.sigma
        if sigma != config.sigma:
            system = make_system(config.system, sigma)
        source = f"{config.algo}:{getattr(config, 'features', '')}"
        csv_path = Path(args.out) if args.out else Path(args.run_dir) / "evaluations.csv"
    else:
        from sdec_trl.baselines import make_controller

        if args.system is None:
            raise ValueError("--controller needs --system.")
        sigma = 0.0 if args.sigma is None else args.sigma
        system = make_system(args.system, sigma)
        policy = make_controller(args.controller, system)
        source, frames = f"controller:{args.controller}", ""
        csv_path = Path(args.out) if args.out else Path("runs") / "evaluations.csv"
    seed = {} if args.seed is None else {"seed": args.seed}
    result = evaluate_policy(policy, system, num_episodes=args.episodes, **seed)
    print(
        f"{source} on {system.name} (sigma={sigma:g}): return {result.mean:.3f} +- "
        f"{result.std:.3f} over {result.num_episodes} episodes "
        f"({result.seconds_per_episode * 1e3:.1f} ms per episode)"
    )
    append_evaluation_row(
        csv_path,
        {
            "source": source,
            "system": system.name,
            "sigma": sigma,
            "episodes": result.num_episodes,
            "mean": result.mean,
            "std": result.std,
            "seconds_per_episode": result.seconds_per_episode,
            "frames": frames,
        },
    )
    return 0


# ---------------------------------------------------------------------------- benchmark
def _parse_overrides(items: Sequence[str]) -> dict:
    from sdec_trl.benchmark import METHODS
    from sdec_trl.training.config import parse_assignment

    out: dict = {}
    for item in items:
        key, value = parse_assignment(item, form="[METHOD.]KEY=VALUE")
        method, dot, field = key.rpartition(".")
        method = method if dot else "*"
        if method != "*" and method not in METHODS:
            raise ValueError(
                f"--set {item!r}: unknown method {method!r}; expected one of {list(METHODS)}."
            )
        out.setdefault(method, {})[field] = value
    return out


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from sdec_trl import benchmark

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}.")
    out = args.out or f"runs/benchmark_{args.scale}"
    try:
        import ray  # noqa: F401
    except ImportError:
        print(f"sdec-trl benchmark: {benchmark.RAY_MISSING}", file=sys.stderr)
        return 2
    try:
        result = benchmark.run(
            out,
            args.scale,
            address=args.address,
            workers=args.workers,
            figures=not args.no_figures,
            progress=not args.no_progress,
            systems=args.systems,
            sigmas=args.sigmas,
            seeds=args.seeds,
            methods=args.methods,
            studies=args.studies,
            overrides=_parse_overrides(args.set),
            report_only=args.report_only,
        )
    except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM (BenchmarkTerminated)
        print(
            f"sdec-trl benchmark: stopped ({str(err) or 'interrupted'}); its trials were stopped too. "
            "The same command resumes it (finished trials are skipped).",
            file=sys.stderr,
        )
        return 143 if isinstance(err, benchmark.BenchmarkTerminated) else 130
    n, failed = len(result["records"]), len(result["failed"])
    done = sum(r["status"] == "done" for r in result["records"])
    print(
        f"benchmark {args.scale}: {done} of {n} trials done, {failed} failed; "
        f"{result['results']}, {result['table']}, {len(result['figures'])} figures in {Path(out) / 'figures'}"
    )
    return 1 if failed else 0


# ---------------------------------------------------------------------------- plot
def _cmd_plot(args: argparse.Namespace) -> int:
    from sdec_trl.training.plotting import plot_runs

    out = args.out or str(Path(args.run_dirs[0]).parent / "learning_curves.png")
    path = plot_runs(args.run_dirs, out, metric=args.metric)
    print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------------- upgrade
def _cmd_upgrade_checkpoint(args: argparse.Namespace) -> int:
    from sdec_trl.training.checkpoint import upgrade_checkpoint

    path = upgrade_checkpoint(args.checkpoint, trust=args.trust)  # refuses without --trust
    print(f"rewrote {path} in the safe checkpoint format")
    return 0


# ---------------------------------------------------------------------------- misc
def _cmd_systems(args: argparse.Namespace) -> int:
    print(
        f"{'name':12s} {'state':>5s} {'action':>6s} {'obs':>4s} {'horizon':>7s} {'dt':>6s}  description"
    )
    for name in SYSTEMS:
        s = make_system(name, sigma=args.sigma)
        print(
            f"{name:12s} {s.state_dim:5d} {s.action_dim:6d} {s.obs_dim:4d} {s.horizon:7d} "
            f"{s.dt:6.3f}  {s.description}"
        )
    return 0


def _cmd_rollout(args: argparse.Namespace) -> int:
    from sdec_trl.envs import make_env

    env = make_env(args.system, num_envs=args.num_envs, sigma=args.sigma, seed=args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    low, high = env.system.action_low.float(), env.system.action_high.float()
    td = env.reset()
    total = torch.zeros(args.num_envs)
    alive = torch.ones(args.num_envs, dtype=torch.bool)
    t0 = time.perf_counter()
    steps = 0
    while alive.any():
        if args.policy == "zero":
            td["action"] = torch.zeros(args.num_envs, env.system.action_dim).clamp(low, high)
        else:
            td["action"] = low + (high - low) * torch.rand(
                args.num_envs, env.system.action_dim, generator=gen
            )
        td = env.step(td)
        nxt = td["next"]
        total += nxt["reward"][:, 0] * alive
        alive &= ~nxt["done"][:, 0]
        td = nxt.clone()
        steps += 1
    elapsed = time.perf_counter() - t0
    print(
        f"{args.system} sigma={args.sigma} policy={args.policy}: return "
        f"{total.mean():.3f} +- {total.std():.3f} over {args.num_envs} episodes "
        f"({args.num_envs * steps / elapsed:.3g} env steps/s)"
    )
    return 0


_SYSTEM_HELP = (
    f"one of {', '.join(sorted(SYSTEMS))}, or a user's system as package.module:attribute "
    "(a ControlSystem or a factory taking sigma=)"
)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the help, the epilog (the recipe table) as written."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``sdec-trl``."""
    parser = argparse.ArgumentParser(
        prog="sdec-trl",
        description="Spectral Dynamics Embedding Control (SDEC) with TorchRL.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    from sdec_trl.training.recipes import recipes_help

    p = sub.add_parser(
        "train",
        help="train SDEC-SAC (or the MLP-critic SAC baseline)",
        formatter_class=_HelpFormatter,
        description="Train on a system with its per-system recipe; any flag overrides it.",
        epilog=recipes_help(),
    )
    p.add_argument(
        "--algo",
        default="sac",
        choices=sorted(_algorithms()),
        help="; ".join(f"{a.name}: {a.description}" for a in _algorithms().values()),
    )
    p.add_argument("--out", default=None, help="run folder (default: runs/<algo>_<features>_...)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out, with its own settings (config.json) and the flags given on top",
    )
    p.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_config_arguments(p, [a.config_class for a in _algorithms().values()])
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval", help="evaluate a saved policy or a model-based controller")
    p.add_argument("run_dir", nargs="?", default=None, help="a run folder of `sdec-trl train`")
    p.add_argument("--checkpoint", default=None, help="a checkpoint file (default: the run's)")
    p.add_argument(
        "--best",
        action="store_true",
        help="the run's best-validation checkpoint (best.pt, runs with --validation-seed)",
    )
    p.add_argument("--controller", default=None, help="a baseline controller instead of a run")
    p.add_argument("--system", default=None, help=_SYSTEM_HELP)
    p.add_argument("--sigma", type=float, default=None, help="noise level (default: the run's)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (default: fixed)")
    p.add_argument("--out", default=None, help="CSV file to append the result to")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("plot", help="learning curves of runs to a PNG")
    p.add_argument("run_dirs", nargs="+")
    p.add_argument("--out", default=None, help="PNG path (default: next to the first run)")
    p.add_argument("--metric", default="eval/return_mean")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser(
        "upgrade-checkpoint",
        help="convert a checkpoint of sdec-trl 0.1 (pickled) to the safe format, in place",
    )
    p.add_argument("checkpoint", help="the checkpoint.pt file")
    p.add_argument(
        "--trust",
        action="store_true",
        help="required: the file is yours (reading the old format can run code it contains)",
    )
    p.set_defaults(func=_cmd_upgrade_checkpoint)

    p = sub.add_parser(
        "benchmark",
        help="the paper's Table I and figures: every system x sigma x method x seed, on Ray",
        formatter_class=_HelpFormatter,
        description=(
            "Runs the grid of a scale on Ray (a local instance, one single-threaded trial per "
            "core, or the cluster at --address) into OUT: each trial an ordinary run folder "
            "under OUT/runs, then OUT/results.csv, OUT/table.md and OUT/figures/*.png. The same "
            "command again skips finished trials and resumes partial ones. Needs Ray: "
            'pip install "sdec-trl[benchmark]".'
        ),
    )
    p.add_argument("--scale", default="smoke", choices=["smoke", "quick", "paper"])
    p.add_argument("--out", default=None, help="benchmark folder (default: runs/benchmark_SCALE)")
    p.add_argument("--systems", nargs="+", default=None, help="narrow the table's systems")
    p.add_argument("--sigmas", nargs="+", type=float, default=None, help="narrow the noise levels")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="the training seeds")
    p.add_argument("--methods", nargs="+", default=None, help="narrow the methods")
    p.add_argument(
        "--studies",
        nargs="+",
        default=["table", "noise", "features", "alpha"],
        choices=["table", "noise", "features", "alpha"],
        help="the table and the sweeps to run",
    )
    p.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="[METHOD.]KEY=VALUE",
        help="override a setting of every trained method (KEY=VALUE) or of one method",
    )
    p.add_argument("--address", default=None, help="an existing Ray cluster (e.g. auto)")
    p.add_argument("--workers", type=int, default=None, help="local trials at once (cores)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write the table, CSV and figures of the trials finished so far",
    )
    p.set_defaults(func=_cmd_benchmark)

    p = sub.add_parser("systems", help="list the built-in systems")
    p.add_argument("--sigma", type=float, default=0.0)
    p.set_defaults(func=_cmd_systems)

    p = sub.add_parser("rollout", help="batched rollout of a random or zero policy")
    p.add_argument("--system", default="pendulum", help=_SYSTEM_HELP)
    p.add_argument("--sigma", type=float, default=0.0)
    p.add_argument("--num-envs", type=int, default=50)
    p.add_argument("--policy", choices=["random", "zero"], default="random")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_rollout)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sdec-trl`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from sdec_trl.errors import NonFiniteError

    try:
        return args.func(args)
    except NonFiniteError as err:
        print(f"sdec-trl {args.command}: non-finite values: {err}", file=sys.stderr)
        return 3
    except ValueError as err:
        print(f"sdec-trl {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a file system that refuses (full disk, permissions)
        print(f"sdec-trl {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
