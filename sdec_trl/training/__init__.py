"""What the SAC pipeline and Algorithm 1 share: evaluation protocol, config, logging, checkpoints."""

from sdec_trl.training.evaluation import (
    EVAL_EPISODES,
    EVAL_SEED,
    EvaluationResult,
    evaluate_policy,
)

__all__ = ["EVAL_EPISODES", "EVAL_SEED", "EvaluationResult", "evaluate_policy"]
