"""Model-based baselines on the known dynamics, each a TorchRL policy.

Every controller is a ``TensorDictModule`` that reads ``"state"`` (and, for the planners,
``"episode_step"``) and writes ``"action"`` inside the action box, so the same ``Collector``, the
evaluation protocol (:func:`sdec_trl.training.evaluate_policy`) and the CLI run it like a trained
policy. :func:`make_controller` is the single entry point:

========== ==================================================================================
name       controller
========== ==================================================================================
lqr        LQR about the system's target equilibrium (:mod:`~sdec_trl.baselines.lqr`)
ilqr       iLQR planned once per episode over the whole horizon, replayed open loop, as the
           paper evaluated it (:class:`~sdec_trl.baselines.mpc.OpenLoopILQR`)
ilqr-mpc   receding-horizon iLQR with warm starts and the LQR cost-to-go as terminal cost
           (:class:`~sdec_trl.baselines.mpc.RecedingHorizonILQR`)
energy     energy-based swing-up / balance with an LQR catch (pendulum, cart-pole, pendubot), a
           PD hover controller (quadrotor) (:mod:`~sdec_trl.baselines.energy`)
cem-mpc    receding-horizon cross-entropy-method MPC on the true model
           (:class:`~sdec_trl.baselines.sampling_mpc.CrossEntropyMPC`): the near-optimal
           reference, for any system, at a large sampling budget
dp         dynamic programming on a state grid (:class:`~sdec_trl.baselines.dp.GridDynamicProgramming`):
           the optimal policy of systems with a 2-D state (the pendulum), the exact reference
========== ==================================================================================

The data-driven baseline of the paper's table, Deep Koopman + MPC (DKUC), learns its model from
interaction and is trained like the learned methods (``sdec-trl train --algo dkuc``,
:mod:`sdec_trl.training.dkuc`); its controller, box-constrained linear MPC on the lifted model,
is :class:`~sdec_trl.baselines.koopman_mpc.LinearMPC`.

The defaults per built-in system (:data:`DEFAULT_OPTIONS`) are chosen so that an evaluation of
50 episodes runs in about a minute or less on two CPU cores; every one can be overridden through
``make_controller(name, system, **options)``.
"""

from __future__ import annotations

from sdec_trl.baselines.controllers import (
    CONTROLLERS,
    DEFAULT_OPTIONS,
    controller_applies,
    lqr_weights,
    make_controller,
)
from sdec_trl.baselines.dp import GridDynamicProgramming
from sdec_trl.baselines.energy import (
    CartPoleEnergyControl,
    CatchSwitch,
    PendubotEnergyControl,
    PendulumEnergyControl,
    QuadrotorHoverControl,
)
from sdec_trl.baselines.ilqr import ILQR, ILQRSolution
from sdec_trl.baselines.koopman_mpc import LinearMPC, QuadraticCost, fit_quadratic_cost
from sdec_trl.baselines.lqr import (
    LinearQuadraticModel,
    LQRFeedback,
    linear_quadratic_model,
    lqr_value_prior,
    make_lqr_policy,
    solve_dare,
)
from sdec_trl.baselines.mpc import OpenLoopILQR, RecedingHorizonILQR
from sdec_trl.baselines.sampling_mpc import CrossEntropyMPC

__all__ = [
    "CONTROLLERS",
    "DEFAULT_OPTIONS",
    "ILQR",
    "CartPoleEnergyControl",
    "CatchSwitch",
    "CrossEntropyMPC",
    "GridDynamicProgramming",
    "ILQRSolution",
    "LQRFeedback",
    "LinearMPC",
    "LinearQuadraticModel",
    "OpenLoopILQR",
    "PendubotEnergyControl",
    "PendulumEnergyControl",
    "QuadraticCost",
    "QuadrotorHoverControl",
    "RecedingHorizonILQR",
    "controller_applies",
    "fit_quadratic_cost",
    "linear_quadratic_model",
    "lqr_value_prior",
    "lqr_weights",
    "make_controller",
    "make_lqr_policy",
    "solve_dare",
]
