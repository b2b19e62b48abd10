"""TrainState: everything a train step reads and writes, as one pytree."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class TrainState:
    """step [] int32 (completed steps, global across stages), params, opt_state,
    key [2] uint32 (the run's training key; step s uses ``fold_in(key, s)``)."""

    step: jnp.ndarray
    params: Any
    opt_state: Any
    key: jnp.ndarray

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def run_keys(seed: int) -> dict:
    """The run's independent key streams: init, train (per-step loss noise), data."""
    root = jax.random.PRNGKey(seed)
    return {name: jax.random.fold_in(root, i) for i, name in enumerate(("init", "train", "data"))}
