"""The shared training loop of every neural method: configs, steps, checkpoints, logs, DDP.

See :mod:`facefactor.train.trainer` for how a method plugs in.
"""

from facefactor.train.checkpoint import (
    Checkpoint,
    checkpoint_exists,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from facefactor.train.distributed import DistInfo, ShardedBatchSampler
from facefactor.train.epoch_eval import epoch_evaluation, run_epoch_evaluations
from facefactor.train.logging import CsvLog, Progress, TensorBoardLog
from facefactor.train.stages import Stage, holdout, restore_best, run_stages, train_config_of
from facefactor.train.trainer import (
    LossFn,
    OptimizerConfig,
    StepContext,
    StepInfo,
    TrainConfig,
    Trainer,
    TrainResult,
    TrainStep,
    make_optimizer,
    make_scheduler,
    seed_everything,
)

__all__ = [
    "epoch_evaluation", "run_epoch_evaluations",
    "Checkpoint",
    "CsvLog",
    "DistInfo",
    "LossFn",
    "OptimizerConfig",
    "Progress",
    "ShardedBatchSampler",
    "Stage",
    "StepContext",
    "StepInfo",
    "TensorBoardLog",
    "TrainConfig",
    "TrainResult",
    "TrainStep",
    "Trainer",
    "checkpoint_exists",
    "holdout",
    "load_checkpoint",
    "make_optimizer",
    "make_scheduler",
    "restore_best",
    "rng_state",
    "run_stages",
    "save_checkpoint",
    "seed_everything",
    "set_rng_state",
    "train_config_of",
]
