"""Control systems: the :class:`ControlSystem` abstraction and the four benchmark systems.

The built-ins follow docs/systems.md exactly; :func:`make_system` builds one by name.
"""

from __future__ import annotations

import importlib
import os
import sys

from sdec_trl.checks import check_nonnegative
from sdec_trl.systems.base import ControlSystem
from sdec_trl.systems.cartpole import make_cartpole
from sdec_trl.systems.pendubot import make_pendubot
from sdec_trl.systems.pendulum import make_pendulum
from sdec_trl.systems.quadrotor2d import make_quadrotor2d
from sdec_trl.systems.reflection import Reflection

__all__ = ["SYSTEMS", "ControlSystem", "Reflection", "is_system_spec", "make_system"]

#: The registry of built-in systems: name -> factory ``(sigma, **options) -> ControlSystem``.
SYSTEMS = {
    "pendulum": make_pendulum,
    "pendubot": make_pendubot,
    "cartpole": make_cartpole,
    "quadrotor2d": make_quadrotor2d,
}


def make_system(name: str, sigma: float = 0.0, **options) -> ControlSystem:
    """Builds a system: a built-in benchmark by name, or a user's from ``"module:attribute"``.

    Args:
        name (str): one of ``"pendulum"``, ``"pendubot"``, ``"cartpole"``, ``"quadrotor2d"``, or
            an import path ``"package.module:attribute"`` (as gymnasium takes ``"module:Class"``)
            naming either a :class:`ControlSystem` (it carries its own noise: ``sigma`` must be 0
            and no option may be given) or a factory called as ``factory(sigma=sigma,
            **options)`` that returns one. The module is imported as is, or from the current
            directory if it is not importable otherwise.
        sigma (float): the noise level; the noise std is ``sigma * dt`` on the coordinates listed
            in docs/systems.md (``sigma = 0`` is noiseless, the paper's "noisy" is 1.0).
        **options: system-specific options, e.g. ``terminate=True`` for the optional training
            termination of ``pendubot`` and ``quadrotor2d``.

    Examples:
        >>> from sdec_trl import make_system
        >>> system = make_system("pendulum", sigma=1.0)
        >>> system.noise_std.tolist()
        [0.0, 0.05]
        >>> make_system("sdec_trl.systems.pendulum:make_pendulum", sigma=1.0).name
        'pendulum'
    """
    check_nonnegative("sigma", sigma)
    if isinstance(name, str) and ":" in name:
        return _import_system(name, float(sigma), options)
    if not isinstance(name, str) or name not in SYSTEMS:
        raise ValueError(
            f"unknown system {name!r}; expected one of {sorted(SYSTEMS)} or a user's system as "
            "'package.module:attribute' (a ControlSystem, or a factory taking sigma=)."
        )
    try:
        return SYSTEMS[name](float(sigma), **options)
    except TypeError as err:
        raise ValueError(f"invalid options {sorted(options)} for system {name!r}: {err}") from err


def is_system_spec(name: str) -> bool:
    """Whether ``name`` names a system :func:`make_system` can build (without building it)."""
    return isinstance(name, str) and (name in SYSTEMS or _split_spec(name) is not None)


def _split_spec(spec: str) -> tuple[str, str] | None:
    module, sep, attribute = spec.partition(":")
    parts = [*module.split("."), *attribute.split(".")]
    if not sep or not all(p.isidentifier() for p in parts):
        return None
    return module, attribute


def _import_system(spec: str, sigma: float, options: dict) -> ControlSystem:
    split = _split_spec(spec)
    if split is None:
        raise ValueError(
            f"system {spec!r} is not an import path 'package.module:attribute' (dotted "
            "identifiers on both sides of one ':')."
        )
    module_name, attribute = split
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name != module_name.split(".")[0] or os.getcwd() in sys.path:
            raise ValueError(f"system {spec!r}: cannot import {module_name!r}: {err}") from err
        sys.path.append(os.getcwd())  # a module next to the user, as `python -m` would see it
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err2:
            raise ValueError(f"system {spec!r}: cannot import {module_name!r}: {err2}") from err2
    target = module
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise ValueError(f"system {spec!r}: module {module_name!r} has no {attribute!r}.")
        target = getattr(target, part)
    if isinstance(target, ControlSystem):
        if sigma != 0.0 or options:
            raise ValueError(
                f"system {spec!r} is a ControlSystem, which carries its own noise and "
                f"termination: leave sigma = 0 (got {sigma:g}) and give no options "
                f"(got {sorted(options)}), or point at a factory taking sigma= instead."
            )
        return target
    if not callable(target):
        raise ValueError(
            f"system {spec!r} must be a ControlSystem or a factory returning one, got "
            f"{type(target).__name__}."
        )
    try:
        system = target(sigma=sigma, **options)
    except TypeError as err:
        raise ValueError(
            f"system {spec!r}: calling it as factory(sigma={sigma:g}"
            f"{''.join(f', {k}=...' for k in sorted(options))}) failed: {err}"
        ) from err
    if not isinstance(system, ControlSystem):
        raise ValueError(
            f"system {spec!r} returned a {type(system).__name__}, not a sdec_trl.ControlSystem."
        )
    return system
