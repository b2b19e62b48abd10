"""Training: configs and presets, the jitted data-parallel train step, checkpoints,
logging and the two-stage loop."""

from recapa_jax.train.checkpoint import (
    CheckpointCorruptError,
    Checkpointer,
    CheckpointError,
    CheckpointMismatchError,
)
from recapa_jax.train.config import (
    PRESETS,
    VARIANTS,
    ExperimentConfig,
    TrainConfig,
    apply_overrides,
    default_config,
    get_config,
    paper_config,
    variant,
)
from recapa_jax.train.evaluate import evaluate
from recapa_jax.train.logging import MetricLogger, NonFiniteLossError
from recapa_jax.train.loop import Phase, TrainResult, build_phases, load_checkpoint, train
from recapa_jax.train.optim import make_optimizer
from recapa_jax.train.sharding import initialize_distributed, make_mesh
from recapa_jax.train.state import TrainState
from recapa_jax.train.step import RetraceError, make_sample_fn, make_train_step, train_step

__all__ = [
    "PRESETS",
    "VARIANTS",
    "CheckpointCorruptError",
    "CheckpointError",
    "CheckpointMismatchError",
    "Checkpointer",
    "ExperimentConfig",
    "MetricLogger",
    "NonFiniteLossError",
    "Phase",
    "RetraceError",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "apply_overrides",
    "build_phases",
    "default_config",
    "evaluate",
    "get_config",
    "initialize_distributed",
    "load_checkpoint",
    "make_mesh",
    "make_optimizer",
    "make_sample_fn",
    "make_train_step",
    "paper_config",
    "train",
    "train_step",
    "variant",
]
