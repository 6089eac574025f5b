"""What the SAC pipeline and Algorithm 1 share: evaluation protocol, config, run folder, driver."""

from sdec_trl.training.checkpoint import CheckpointError
from sdec_trl.training.config import (
    FEATURES,
    NPGConfig,
    SACConfig,
    TrainConfig,
    config_from_dict,
    load_config,
)
from sdec_trl.training.evaluation import (
    EVAL_EPISODES,
    EVAL_SEED,
    EvaluationResult,
    evaluate_policy,
)
from sdec_trl.training.npg import NPGTrainer, make_npg_components
from sdec_trl.training.run import RunDirectory, append_evaluation_row, read_scalar
from sdec_trl.training.sac import SACTrainer, make_sac_components
from sdec_trl.training.trainer import Trainer, TrainingDivergedError
from sdec_trl.training.update import FusedUpdate

__all__ = [
    "EVAL_EPISODES",
    "EVAL_SEED",
    "FEATURES",
    "CheckpointError",
    "EvaluationResult",
    "FusedUpdate",
    "NPGConfig",
    "NPGTrainer",
    "RunDirectory",
    "SACConfig",
    "SACTrainer",
    "TrainConfig",
    "Trainer",
    "TrainingDivergedError",
    "append_evaluation_row",
    "config_from_dict",
    "evaluate_policy",
    "load_config",
    "make_npg_components",
    "make_sac_components",
    "read_scalar",
]
