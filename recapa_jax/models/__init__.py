"""Flax modules of ReCAPA and the pure functions training and inference call."""

from recapa_jax.models.config import (
    LEVELS,
    MODULE_NAMES,
    PARAM_GROUPS,
    ModelConfig,
    paper_model_config,
)
from recapa_jax.models.recapa import (
    Recapa,
    action_logits,
    as_model,
    init_params,
    predict_subgoal,
    prompt_tokens,
    subgoal_representation,
    subgoal_text_embeddings,
    trajectory_tokens,
)
from recapa_jax.models.types import Batch, Views, Window, append_step, empty_window, zero_batch

__all__ = [
    "LEVELS",
    "Batch",
    "Views",
    "Window",
    "append_step",
    "empty_window",
    "zero_batch",
    "MODULE_NAMES",
    "PARAM_GROUPS",
    "ModelConfig",
    "Recapa",
    "action_logits",
    "as_model",
    "init_params",
    "paper_model_config",
    "predict_subgoal",
    "prompt_tokens",
    "subgoal_representation",
    "subgoal_text_embeddings",
    "trajectory_tokens",
]
