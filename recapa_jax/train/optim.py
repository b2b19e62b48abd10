"""Optimiser: AdamW with a linear warm-up + cosine schedule (paper Appendix A), global-norm
clipping, and frozen parameter groups through ``optax.multi_transform`` / ``set_to_zero``."""

from __future__ import annotations

from collections.abc import Iterable

import jax
import optax

from recapa_jax.models.config import ALWAYS_FROZEN, MODULE_NAMES, PARAM_GROUPS
from recapa_jax.train.config import TrainConfig

# Stage 1 (contrastive pre-training) updates only the window encoders.
STAGE1_TRAINABLE = ("action_encoder", "subgoal_encoder", "trajectory_encoder")


def resolve_frozen(names: Iterable[str], params: dict) -> tuple[str, ...]:
    """Group or module names -> the top-level modules present in ``params`` to freeze."""
    present = set(params["params"])
    out = set()
    for name in names:
        if name in PARAM_GROUPS:
            out.update(PARAM_GROUPS[name])
        elif name in MODULE_NAMES:
            out.add(name)
        else:
            raise ValueError(
                f"cannot freeze {name!r}: not a parameter group {sorted(PARAM_GROUPS)} "
                f"nor a module name {list(MODULE_NAMES)}"
            )
    return tuple(sorted(out & present))


def lr_schedule(cfg: TrainConfig, num_steps: int) -> optax.Schedule:
    """Linear warm-up to ``learning_rate`` over ``warmup_steps``, cosine decay to 0 at
    ``num_steps``."""
    warmup = min(cfg.warmup_steps, max(num_steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=warmup,
        decay_steps=max(num_steps, warmup + 1),
        end_value=0.0,
    )


def make_optimizer(
    cfg: TrainConfig, num_steps: int, frozen: tuple[str, ...], params: dict
) -> optax.GradientTransformation:
    """AdamW (+ clipping) on trainable modules, ``set_to_zero`` on ``frozen`` modules.

    ``frozen`` are top-level module names (see :func:`resolve_frozen`).
    """
    inner = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip > 0 else []
    inner.append(
        optax.adamw(
            lr_schedule(cfg, num_steps), b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay
        )
    )
    # One flat vector for the update: far fewer ops to compile than one update per leaf.
    adamw = optax.flatten(optax.chain(*inner))
    if not frozen:
        return adamw
    unknown = set(frozen) - set(params["params"])
    if unknown:
        raise ValueError(f"frozen modules {sorted(unknown)} are not in the parameters")
    label = lambda name, sub: jax.tree.map(lambda _: "frozen" if name in frozen else "train", sub)
    labels = {"params": {name: label(name, sub) for name, sub in params["params"].items()}}
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, labels)


def stage_frozen(stage: int, frozen_names: tuple[str, ...], params: dict) -> tuple[str, ...]:
    """Modules frozen in a stage: stage 1 freezes everything but the window encoders; every
    stage freezes the modules that are never trained (``ALWAYS_FROZEN``)."""
    if stage == 1:
        return tuple(sorted(n for n in params["params"] if n not in STAGE1_TRAINABLE))
    return resolve_frozen((*frozen_names, *ALWAYS_FROZEN), params)
