"""MONAI / ignite engines of IGG: the stage-1 (NeurEPDiff) trainer."""

from .stage1 import (
    ModelConfig,
    PairPrepareBatch,
    Stage1Evaluator,
    Stage1Schedule,
    Stage1Trainer,
    build_stage1_evaluator,
    build_stage1_trainer,
    latest_checkpoint,
    load_autoencoder,
    stage1_validation_metrics,
    train_autoencoder,
)

__all__ = [
    "Stage1Schedule",
    "PairPrepareBatch",
    "Stage1Trainer",
    "Stage1Evaluator",
    "ModelConfig",
    "build_stage1_trainer",
    "build_stage1_evaluator",
    "stage1_validation_metrics",
    "train_autoencoder",
    "latest_checkpoint",
    "load_autoencoder",
]
