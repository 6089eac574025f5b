"""The controller registry: :func:`make_controller` builds any baseline by name.

Each factory ``_make_<name>(system, **options)`` builds one controller of
:mod:`sdec_trl.baselines` from a system and keyword options; :data:`CONTROLLERS` maps names to
factories and :data:`DEFAULT_OPTIONS` holds the per-system defaults (see the package docstring
for the table of controllers).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence

from tensordict.nn import TensorDictModule

from sdec_trl.baselines.dp import GridDynamicProgramming
from sdec_trl.baselines.energy import (
    CartPoleEnergyControl,
    CatchSwitch,
    PendubotEnergyControl,
    PendulumEnergyControl,
    QuadrotorHoverControl,
)
from sdec_trl.baselines.ilqr import ILQR
from sdec_trl.baselines.lqr import LQRFeedback, linear_quadratic_model, make_lqr_policy
from sdec_trl.baselines.mpc import OpenLoopILQR, RecedingHorizonILQR
from sdec_trl.baselines.sampling_mpc import CrossEntropyMPC
from sdec_trl.checks import check_int
from sdec_trl.systems import ControlSystem, quadrotor2d

__all__ = [
    "CONTROLLERS",
    "DEFAULT_OPTIONS",
    "controller_applies",
    "lqr_weights",
    "make_controller",
]

_UNSET = object()

#: Per built-in system and controller, the options :func:`make_controller` uses unless given.
#: ``state_cost`` / ``action_cost`` are diagonal weights added to the LQR's quadratic expansion of
#: the reward where the reward leaves a mode or the action unweighted (the cart-pole's cart, the
#: quadrotor's thrusts): without them the Riccati equation has no stabilising solution.
DEFAULT_OPTIONS: dict[str, dict[str, dict]] = {
    "pendulum": {
        "lqr": {},
        "ilqr": {"max_iter": 100, "initial_guess": ("target", "lqr", "mpc")},
        "ilqr-mpc": {
            "horizon": 40,
            "replan_every": 1,
            "iterations": 3,
            "initial_iterations": 100,
            "terminal_cost": False,
        },
        "energy": {"catch_level": 2.0},
        # the velocity is clipped to [-8, 8] by the dynamics; the angle is periodic
        "dp": {"state_low": (None, -8.0), "state_high": (None, 8.0)},
    },
    "pendubot": {
        "lqr": {},
        # the cheapest plan of three initial guesses: -2.89 against -3.43 with the MPC guess
        # alone, the near-optimal reference of benchmarks/RESULTS.md (issue 11, finding 11)
        "ilqr": {"max_iter": 100, "initial_guess": ("target", "lqr", "mpc")},
        # horizon 40, re-planning every step: -8.27 against -8.46 with horizon 20 every 2 steps
        # (sigma 1; chosen on other starts; horizon 100 re-plans worse, -12.5, and the LQR
        # terminal cost, which asks link 2 to stand up, fails: finding 11)
        "ilqr-mpc": {
            "horizon": 40,
            "replan_every": 1,
            "iterations": 3,
            "initial_iterations": 100,
            "initial_guess": ("target", "lqr"),
            "terminal_cost": False,
        },
        "energy": {"catch_level": 1.0},
    },
    "cartpole": {
        "lqr": {"state_cost": [0.1, 0.01, 0.0, 0.01], "action_cost": 0.01},
        "ilqr": {"max_iter": 100, "initial_guess": ("target", "lqr", "mpc")},
        "ilqr-mpc": {"horizon": 80, "replan_every": 1, "iterations": 3, "initial_iterations": 100},
        "energy": {"catch_level": 2.0},
    },
    "quadrotor2d": {
        "lqr": {
            "state_cost": list(quadrotor2d.REGULARISING_STATE_COST),
            "action_cost": quadrotor2d.REGULARISING_ACTION_COST,
        },
        "ilqr": {"max_iter": 50, "initial_guess": "lqr"},
        "ilqr-mpc": {
            "horizon": 30,
            "replan_every": 1,
            "iterations": 2,
            "initial_iterations": 50,
            "initial_guess": "lqr",
        },
        "energy": {},
    },
}

_LQR_KEYS = ("state_cost", "action_cost")


def _defaults(system: ControlSystem, controller: str) -> dict:
    return dict(DEFAULT_OPTIONS.get(system.name, {}).get(controller, {}))


def lqr_weights(system: ControlSystem, state_cost=_UNSET, action_cost=_UNSET) -> dict:
    """The LQR weights ``{"state_cost", "action_cost"}``: the caller's, else the system's.

    The system's are its ``"lqr"`` entry of :data:`DEFAULT_OPTIONS` (``None``: the weights of
    :func:`~sdec_trl.baselines.lqr.linear_quadratic_model` alone); the LQR controller, the
    iLQR-MPC terminal cost and the spectral critic's value prior all take them from here.

    Examples:
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines.controllers import lqr_weights
        >>> sorted(lqr_weights(make_system("pendulum"), action_cost=0.5).items())[0]
        ('action_cost', 0.5)
    """
    base = _defaults(system, "lqr")
    out = {}
    for key, value in (("state_cost", state_cost), ("action_cost", action_cost)):
        out[key] = base.get(key) if value is _UNSET else value
    return out


def _make_lqr(
    system: ControlSystem,
    *,
    state_cost: float | Sequence[float] | None = _UNSET,
    action_cost: float | Sequence[float] | None = _UNSET,
) -> TensorDictModule:
    system.require_target("controller 'lqr'")
    return make_lqr_policy(system, **lqr_weights(system, state_cost, action_cost))


_GUESSES = ("target", "lqr", "mpc")


def _initial_policy(system: ControlSystem, initial_guess, weights: dict):
    """The cold start(s) of iLQR: ``"target"`` (the constant target action, ``None``), ``"lqr"``
    (the closed loop of the LQR feedback) or ``"mpc"`` (the closed loop of the default
    ``ilqr-mpc`` controller, on the model); a sequence of them is a multi-start."""
    guesses = [initial_guess] if isinstance(initial_guess, str) else list(initial_guess)
    if not guesses or any(not isinstance(g, str) or g not in _GUESSES for g in guesses):
        raise ValueError(
            f"initial_guess must be one of {list(_GUESSES)} or a non-empty sequence of them, "
            f"got {initial_guess!r}."
        )
    policies = []
    for guess in guesses:
        if guess == "target":
            policies.append(None)
        elif guess == "lqr":
            system.require_target("controller 'ilqr with initial_guess=lqr'")
            model = linear_quadratic_model(system, **weights)
            policies.append(LQRFeedback(system, model.K, model.target_state, model.target_action))
        else:
            options = _defaults(system, "ilqr-mpc")
            inner = options.get("initial_guess", "target")
            inner = [inner] if isinstance(inner, str) else list(inner)
            options["initial_guess"] = [g for g in inner if g != "mpc"] or "target"
            policies.append(_make_ilqr_mpc(system, **options).module)
    return policies


def _make_ilqr(
    system: ControlSystem,
    *,
    horizon: int | None = None,
    max_iter: int = 100,
    tol: float = 1e-7,
    mu_init: float = 1e-3,
    line_search_steps: int = 8,
    initial_guess: str | Sequence[str] = "target",
    state_cost: float | Sequence[float] | None = _UNSET,
    action_cost: float | Sequence[float] | None = _UNSET,
) -> TensorDictModule:
    horizon = system.horizon if horizon is None else check_int("horizon", horizon)
    weights = lqr_weights(system, state_cost, action_cost)
    planner = ILQR(
        system,
        horizon,
        max_iter=max_iter,
        tol=tol,
        mu_init=mu_init,
        line_search_steps=line_search_steps,
        initial_policy=_initial_policy(system, initial_guess, weights),
    )
    return TensorDictModule(
        OpenLoopILQR(planner), in_keys=["state", "episode_step"], out_keys=["action"]
    )


def _make_ilqr_mpc(
    system: ControlSystem,
    *,
    horizon: int = 40,
    replan_every: int = 1,
    iterations: int = 3,
    initial_iterations: int = 100,
    terminal_cost: bool = True,
    feedback: bool = True,
    tol: float = 1e-7,
    mu_init: float = 1e-3,
    line_search_steps: int = 8,
    initial_guess: str | Sequence[str] = "target",
    replan_with_lqr: bool = True,
    state_cost: float | Sequence[float] | None = _UNSET,
    action_cost: float | Sequence[float] | None = _UNSET,
) -> TensorDictModule:
    horizon = check_int("horizon", horizon)
    weights = lqr_weights(system, state_cost, action_cost)
    initial_policy = _initial_policy(system, initial_guess, weights)
    terminal_weight = gain = restart = None
    if terminal_cost or replan_with_lqr:
        system.require_target("controller 'ilqr-mpc (with terminal_cost or replan_with_lqr)'")
        model = linear_quadratic_model(system, **weights)
        if terminal_cost:
            terminal_weight, gain = model.P, model.K
        if replan_with_lqr:
            restart = LQRFeedback(system, model.K, model.target_state, model.target_action)
    planner = ILQR(
        system,
        horizon,
        max_iter=initial_iterations,
        tol=tol,
        mu_init=mu_init,
        line_search_steps=line_search_steps,
        terminal_weight=terminal_weight,
        initial_policy=initial_policy,
    )
    module = RecedingHorizonILQR(
        planner,
        replan_every=replan_every,
        iterations=iterations,
        initial_iterations=initial_iterations,
        feedback=feedback,
        terminal_gain=gain,
        restart_policy=restart,
    )
    return TensorDictModule(module, in_keys=["state", "episode_step"], out_keys=["action"])


_SWING_UP: dict[str, Callable] = {
    "pendulum": PendulumEnergyControl,
    "cartpole": CartPoleEnergyControl,
    "pendubot": PendubotEnergyControl,
}


def _make_energy(
    system: ControlSystem,
    *,
    catch_level: float = 2.0,
    state_cost: float | Sequence[float] | None = _UNSET,
    action_cost: float | Sequence[float] | None = _UNSET,
    **gains,
) -> TensorDictModule:
    supported = sorted([*_SWING_UP, "quadrotor2d"])
    if system.name not in supported:
        raise ValueError(
            f"the energy-based controller has no law for system {system.name!r}; expected one "
            f"of the built-in systems {supported}."
        )
    law_cls = QuadrotorHoverControl if system.name == "quadrotor2d" else _SWING_UP[system.name]
    accepted = sorted(inspect.signature(law_cls).parameters)
    unknown = sorted(set(gains) - set(accepted))
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for controller 'energy' on system {system.name!r}; "
            f"accepted: {sorted(['catch_level', 'state_cost', 'action_cost', *accepted])}."
        )
    law = law_cls(**gains)
    if system.name == "quadrotor2d":
        return TensorDictModule(law, in_keys=["state"], out_keys=["action"])
    model = linear_quadratic_model(system, **lqr_weights(system, state_cost, action_cost))
    lqr = LQRFeedback(system, model.K, model.target_state, model.target_action)
    switch = CatchSwitch(system, law, lqr, model.P, catch_level)
    return TensorDictModule(switch, in_keys=["state"], out_keys=["action"])


def _make_cem_mpc(system: ControlSystem, **options) -> TensorDictModule:
    module = CrossEntropyMPC(system, **options)
    return TensorDictModule(module, in_keys=["state", "episode_step"], out_keys=["action"])


def _make_dp(system: ControlSystem, **options) -> TensorDictModule:
    module = GridDynamicProgramming(system, **options)
    return TensorDictModule(module, in_keys=["state", "episode_step"], out_keys=["action"])


# make_controller reads a factory's keyword-only options from its signature: these are
# CrossEntropyMPC's and GridDynamicProgramming's, declared there once
_make_cem_mpc.__signature__ = inspect.signature(CrossEntropyMPC)
_make_dp.__signature__ = inspect.signature(GridDynamicProgramming)


#: The registry of controllers: name -> factory ``(system, **options) -> TensorDictModule``.
CONTROLLERS: dict[str, Callable[..., TensorDictModule]] = {
    "lqr": _make_lqr,
    "ilqr": _make_ilqr,
    "ilqr-mpc": _make_ilqr_mpc,
    "energy": _make_energy,
    "cem-mpc": _make_cem_mpc,
    "dp": _make_dp,
}


def controller_applies(name: str, system: ControlSystem) -> bool:
    """Whether the controller ``name`` can be built for ``system`` at all (the grid DP needs a
    2-D state and a 1-D action; every other controller applies to every system)."""
    if name == "dp":
        return GridDynamicProgramming.solves(system)
    return True


def make_controller(name: str, system: ControlSystem, **options) -> TensorDictModule:
    """Builds a model-based controller for ``system`` as a TorchRL policy.

    Args:
        name (str): one of ``"lqr"``, ``"ilqr"``, ``"ilqr-mpc"``, ``"energy"``, ``"cem-mpc"``,
            ``"dp"``.
        system (ControlSystem): the system to control (its noise-free dynamics are the model).
        **options: controller options, overriding :data:`DEFAULT_OPTIONS` for the system:

            - ``lqr``: ``state_cost``, ``action_cost`` (diagonal weights added to ``Q``, ``R``).
            - ``ilqr``: ``horizon`` (default: the system's), ``max_iter``, ``tol``, ``mu_init``,
              ``line_search_steps``, ``initial_guess`` (``"target"``: the constant target
              action; ``"lqr"``: the LQR closed loop; ``"mpc"``: the closed loop of the default
              ``ilqr-mpc`` on the noise-free model; or a sequence of them, a multi-start),
              ``state_cost``, ``action_cost`` (of that LQR).
            - ``ilqr-mpc``: ``horizon``, ``replan_every``, ``iterations`` (per re-plan),
              ``initial_iterations`` (the cold plan at the episode start), ``initial_guess``,
              ``terminal_cost`` (the LQR cost-to-go, default True), ``replan_with_lqr`` (each
              re-plan also starts from the LQR closed loop, default True), ``feedback`` (the
              iLQR gains between re-plans), ``tol``, ``mu_init``, ``line_search_steps``,
              ``state_cost``, ``action_cost`` (of the terminal LQR).
            - ``energy``: ``catch_level`` (the LQR catch region ``e^T P e < level``),
              ``state_cost``, ``action_cost`` (of the catch LQR), and the gains of the law
              (see :mod:`sdec_trl.baselines.energy`).
            - ``cem-mpc``: see :class:`~sdec_trl.baselines.sampling_mpc.CrossEntropyMPC`.
            - ``dp``: ``state_low``, ``state_high`` (the grid's box), ``grid``, ``actions``,
              ``quadrature``, ``horizon``, ``discount``, ``stationary`` (see
              :class:`~sdec_trl.baselines.dp.GridDynamicProgramming`; 2-D states only).

    Returns:
        A ``TensorDictModule`` writing ``"action"``: from ``"state"`` (``lqr``, ``energy``) or
        from ``"state"`` and ``"episode_step"`` (``ilqr``, ``ilqr-mpc``, ``cem-mpc``, ``dp``).

    Raises:
        ValueError: for an unknown controller or option, a system the controller does not
            support, a horizon < 1, or a system without a target equilibrium where one is
            needed.

    Examples:
        >>> from sdec_trl import make_system
        >>> from sdec_trl.baselines import make_controller
        >>> from sdec_trl.evaluation import evaluate_policy
        >>> system = make_system("pendubot", sigma=1.0)
        >>> policy = make_controller("energy", system)
        >>> policy.in_keys, policy.out_keys
        (['state'], ['action'])
        >>> evaluate_policy(policy, system, num_episodes=5).mean > -20
        True
    """
    if not isinstance(name, str) or name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)}.")
    if not isinstance(system, ControlSystem):
        raise ValueError(f"system must be a sdec_trl.ControlSystem, got {type(system).__name__}.")
    factory = CONTROLLERS[name]
    params = inspect.signature(factory).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    accepted = sorted(k for k, p in params.items() if k != "system" and p.kind is p.KEYWORD_ONLY)
    unknown = sorted(set(options) - set(accepted))
    if unknown and not takes_any:
        raise ValueError(
            f"unknown option(s) {unknown} for controller {name!r}; accepted: {accepted}."
        )
    merged = _defaults(system, name)
    merged.update(options)
    return factory(system, **merged)
