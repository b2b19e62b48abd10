"""Training: the train config, the jitted data-parallel train step, checkpoints, logging,
the two-stage loop and the offline accuracies of a trained model."""

from recapa_jax.tracing import RetraceError
from recapa_jax.train.checkpoint import (
    CheckpointCorruptError,
    Checkpointer,
    CheckpointError,
    CheckpointMismatchError,
)
from recapa_jax.train.config import TrainConfig, TrainingConfig, paper_train_config
from recapa_jax.train.logging import MetricLogger, NonFiniteLossError
from recapa_jax.train.loop import Phase, TrainResult, build_phases, load_checkpoint, train
from recapa_jax.train.offline import offline_accuracies
from recapa_jax.train.optim import make_optimizer
from recapa_jax.train.sharding import initialize_distributed, make_mesh
from recapa_jax.train.state import TrainState
from recapa_jax.train.step import make_sample_fn, make_train_step, train_step

__all__ = [
    "CheckpointCorruptError",
    "CheckpointError",
    "CheckpointMismatchError",
    "Checkpointer",
    "MetricLogger",
    "NonFiniteLossError",
    "Phase",
    "RetraceError",
    "TrainConfig",
    "TrainResult",
    "TrainingConfig",
    "TrainState",
    "build_phases",
    "initialize_distributed",
    "load_checkpoint",
    "make_mesh",
    "make_optimizer",
    "make_sample_fn",
    "offline_accuracies",
    "paper_train_config",
    "make_train_step",
    "train",
    "train_step",
]
