"""The algorithms of the library, each registered once: its config, trainer and components.

The CLI (``sdec-trl train --algo``, ``sdec-trl eval RUN``), the stored configs
(:func:`~sdec_trl.training.config.config_from_dict`), the recipes and the Python API all read
:data:`ALGORITHMS`; an algorithm's module registers itself with :func:`register_algorithm`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = [
    "ALGORITHMS",
    "Algorithm",
    "get_algorithm",
    "load_run_policy",
    "make_trainer",
    "register_algorithm",
]


@dataclass(frozen=True)
class Algorithm:
    """One training algorithm.

    Attributes:
        name: the ``--algo`` name and the config's ``algo``.
        config_class: its :class:`~sdec_trl.training.config.TrainConfig` subclass.
        trainer_class: its :class:`~sdec_trl.training.trainer.Trainer` subclass.
        make_components: ``(config, system, device=None) -> dict`` of its modules, with the
            policy under ``"actor"`` (what evaluating a saved run rebuilds).
        load_policy: ``(components, algo_state) -> None``: restores the policy's weights from
            the ``"algo"`` part of a checkpoint.
        description: one line for ``--help``.
    """

    name: str
    config_class: type
    trainer_class: type
    make_components: Callable[..., dict[str, Any]]
    load_policy: Callable[[dict[str, Any], dict[str, Any]], None]
    description: str = ""

    def policy_from_checkpoint(self, config, system, algo_state, device=None):
        """The trained policy of a run: its components rebuilt, the weights restored."""
        parts = self.make_components(config, system, device=device)
        self.load_policy(parts, algo_state)
        return parts["actor"]


#: ``name -> Algorithm``, filled by the algorithms' modules when ``sdec_trl.training`` loads.
ALGORITHMS: dict[str, Algorithm] = {}


def register_algorithm(algorithm: Algorithm) -> Algorithm:
    """Adds ``algorithm`` to :data:`ALGORITHMS` (its config's ``algo`` must be its name)."""
    if algorithm.config_class.algo != algorithm.name:
        raise ValueError(
            f"algorithm {algorithm.name!r}: its config class says algo="
            f"{algorithm.config_class.algo!r}."
        )
    ALGORITHMS[algorithm.name] = algorithm
    return algorithm


def get_algorithm(name: str, where: str = "") -> Algorithm:
    """The registered algorithm ``name``; a ValueError naming the known ones otherwise."""
    import sdec_trl.training  # noqa: F401  (its modules register the algorithms)

    if name not in ALGORITHMS:
        where = f" {where}" if where else ""
        raise ValueError(
            f"unknown algorithm {name!r}{where}; expected one of {sorted(ALGORITHMS)}."
        )
    return ALGORITHMS[name]


def make_trainer(config, run_dir, **kwargs):
    """The trainer of ``config``: its algorithm's, or with ``config.restarts > 1`` a
    :class:`~sdec_trl.training.restarts.RestartsTrainer` over it; ``kwargs`` as for a
    :class:`~sdec_trl.training.trainer.Trainer` (``resume``, ``overwrite``, ``progress``,
    ``system``)."""
    if getattr(config, "restarts", 1) > 1:
        from sdec_trl.training.restarts import RestartsTrainer

        return RestartsTrainer(config, run_dir, **kwargs)
    return get_algorithm(config.algo).trainer_class(config, run_dir, **kwargs)


def load_run_policy(run_dir, checkpoint=None):
    """The trained policy of a run folder, with the system it was trained on.

    Args:
        run_dir (str or Path): a run folder of ``sdec-trl train`` (or of a trainer).
        checkpoint (str or Path, optional): a checkpoint file (default: the run's; for a run
            of restarts, its ``best.pt``: the restart chosen on validation starts).

    Returns:
        ``(policy, system, config, frames)``: the policy (a TorchRL module; run it under the
        evaluation protocol with :func:`sdec_trl.evaluate_policy`), the system rebuilt from
        ``config.system`` (a built-in name or ``"package.module:attribute"``) at the run's
        noise level, the run's config, and the frames the checkpoint was trained for.

    Raises:
        ValueError: not a run folder, a checkpoint of another run, or a run trained on a
            ControlSystem object passed from Python (whose ``config.system`` is only its name).
    """
    from sdec_trl.systems import is_system_spec, make_system
    from sdec_trl.training.config import load_config
    from sdec_trl.training.run import RunDirectory

    run = RunDirectory(run_dir)
    if not run.config_path.exists():
        raise ValueError(f"{run_dir} is not a run folder (no config.json).")
    config = load_config(run.config_path)
    if not is_system_spec(config.system):
        raise ValueError(
            f"{run_dir} was trained on a user's ControlSystem {config.system!r} given from "
            "Python: evaluate it from Python with sdec_trl.evaluate_policy on that system, or "
            "train with --system package.module:attribute so the run can find it."
        )
    expected = config
    if config.restarts > 1:
        from sdec_trl.training.restarts import restart_config, restart_index

        if checkpoint is None:
            checkpoint = run.best_path
            if not checkpoint.exists():
                raise ValueError(
                    f"{run_dir} is a run of {config.restarts} restarts without a best.pt yet "
                    "(it is written when the first restart finishes)."
                )
        state = run.load_checkpoint(checkpoint)
        expected = restart_config(config, restart_index(config, state["config"].seed))
    else:
        state = run.load_checkpoint(checkpoint)
    if state["config"].differences(expected):
        raise ValueError(
            f"the checkpoint does not belong to the run in {run_dir}: "
            f"{state['config'].differences(expected)}"
        )
    system = make_system(config.system, config.sigma)
    algorithm = get_algorithm(config.algo, f"in {run.config_path}")
    policy = algorithm.policy_from_checkpoint(expected, system, state["algo"])
    return policy, system, config, state["frames"]
