"""Environments: the batched TorchRL :class:`ControlEnv` and the gymnasium adapter."""

from sdec_trl.envs.control_env import ControlEnv, make_env
from sdec_trl.envs.gym import GYM_IDS, ControlSystemGymEnv, register_gym_envs
from sdec_trl.envs.transforms import DiscountedResets, ExploringStarts

__all__ = [
    "GYM_IDS",
    "ControlEnv",
    "ControlSystemGymEnv",
    "DiscountedResets",
    "ExploringStarts",
    "make_env",
    "register_gym_envs",
]
