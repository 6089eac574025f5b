"""Control systems: the :class:`ControlSystem` abstraction and the four benchmark systems.

The built-ins follow docs/systems.md exactly; :func:`make_system` builds one by name.
"""

from __future__ import annotations

from sdec_trl.checks import check_nonnegative
from sdec_trl.systems.base import ControlSystem
from sdec_trl.systems.cartpole import make_cartpole
from sdec_trl.systems.pendubot import make_pendubot
from sdec_trl.systems.pendulum import make_pendulum
from sdec_trl.systems.quadrotor2d import make_quadrotor2d

__all__ = ["SYSTEMS", "ControlSystem", "make_system"]

#: The registry of built-in systems: name -> factory ``(sigma, **options) -> ControlSystem``.
SYSTEMS = {
    "pendulum": make_pendulum,
    "pendubot": make_pendubot,
    "cartpole": make_cartpole,
    "quadrotor2d": make_quadrotor2d,
}


def make_system(name: str, sigma: float = 0.0, **options) -> ControlSystem:
    """Builds a built-in benchmark system by name.

    Args:
        name (str): one of ``"pendulum"``, ``"pendubot"``, ``"cartpole"``, ``"quadrotor2d"``.
        sigma (float): the noise level; the noise std is ``sigma * dt`` on the coordinates listed
            in docs/systems.md (``sigma = 0`` is noiseless, the paper's "noisy" is 1.0).
        **options: system-specific options, e.g. ``terminate=True`` for the optional training
            termination of ``pendubot`` and ``quadrotor2d``.

    Examples:
        >>> from sdec_trl import make_system
        >>> system = make_system("pendulum", sigma=1.0)
        >>> system.noise_std.tolist()
        [0.0, 0.05]
    """
    if not isinstance(name, str) or name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; expected one of {sorted(SYSTEMS)}.")
    check_nonnegative("sigma", sigma)
    try:
        return SYSTEMS[name](float(sigma), **options)
    except TypeError as err:
        raise ValueError(f"invalid options {sorted(options)} for system {name!r}: {err}") from err
