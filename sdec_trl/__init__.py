"""sdec-trl: Spectral Dynamics Embedding Control (SDEC) as a TorchRL modular pipeline.

The public API re-exports what users name most: the control-problem abstraction
(:class:`ControlSystem`, :func:`make_system`), the batched environment (:func:`make_env`) and
the evaluation protocol (:func:`evaluate_policy`).
Importing the package registers the ``sdec_trl/...`` gymnasium environments.
"""

from sdec_trl.envs import ControlEnv, ControlSystemGymEnv, make_env, register_gym_envs
from sdec_trl.errors import NonFiniteError
from sdec_trl.evaluation import EvaluationResult, evaluate_policy
from sdec_trl.systems import SYSTEMS, ControlSystem, Reflection, make_system

__version__ = "0.2.0"

__all__ = [
    "SYSTEMS",
    "ControlEnv",
    "ControlSystem",
    "ControlSystemGymEnv",
    "EvaluationResult",
    "NonFiniteError",
    "Reflection",
    "__version__",
    "evaluate_policy",
    "make_env",
    "make_system",
]

register_gym_envs()
