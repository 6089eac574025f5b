"""Training: the algorithms' configs and trainers, their registry, run folders and checkpoints.

The evaluation protocol they share lives in :mod:`sdec_trl.evaluation`.
"""

from sdec_trl.training.checkpoint import CheckpointError
from sdec_trl.training.config import (
    FEATURES,
    DKUCConfig,
    NPGConfig,
    SACConfig,
    TrainConfig,
    config_from_dict,
    load_config,
)
from sdec_trl.training.dkuc import DKUCTrainer, make_dkuc_components
from sdec_trl.training.npg import NPGTrainer, make_npg_components
from sdec_trl.training.registry import ALGORITHMS, get_algorithm, load_run_policy, make_trainer
from sdec_trl.training.restarts import RestartsTrainer, restart_seed, train_restart
from sdec_trl.training.run import RunDirectory, append_evaluation_row, read_scalar
from sdec_trl.training.sac import SACTrainer, make_sac_components
from sdec_trl.training.trainer import Trainer, TrainingDivergedError

__all__ = [
    "ALGORITHMS",
    "FEATURES",
    "CheckpointError",
    "DKUCConfig",
    "DKUCTrainer",
    "NPGConfig",
    "NPGTrainer",
    "RestartsTrainer",
    "RunDirectory",
    "SACConfig",
    "SACTrainer",
    "TrainConfig",
    "Trainer",
    "TrainingDivergedError",
    "append_evaluation_row",
    "config_from_dict",
    "get_algorithm",
    "load_config",
    "load_run_policy",
    "make_dkuc_components",
    "make_npg_components",
    "make_sac_components",
    "make_trainer",
    "read_scalar",
    "restart_seed",
    "train_restart",
]
