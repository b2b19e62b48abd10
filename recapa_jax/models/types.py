"""The model's input contract: step windows and training batches.

These pytrees are what every model function takes; the data pipeline
(:mod:`recapa_jax.data.windows`) builds them from episodes and the inference
policy builds them step by step from its buffers. They live under the model so
that nothing in ``models/``, ``losses/`` or ``inference/`` imports ``data/``.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from recapa_jax.models.config import LEVELS, ModelConfig


@struct.dataclass
class Window:
    """A right-aligned step window. obs [..., L, O] float32, actions [..., L] int32,
    valid [..., L] bool (last entry = the anchor step)."""

    obs: jnp.ndarray
    actions: jnp.ndarray
    valid: jnp.ndarray


@struct.dataclass
class Views:
    """The three level windows of one anchor (subgoal / trajectory None when off)."""

    action: Window
    subgoal: Window | None
    trajectory: Window | None


@struct.dataclass
class Batch:
    """One training batch of B anchors (see the module docstring for alignment).

    - action [B, Wa], subgoal [B, Ns] | None, trajectory [B, Tc] | None : Window
    - negatives      {level: [B, N, L_level] int32} hard-negative action sequences
    - neg_valid      {level: [B, N] bool}
    - neg_kind       [B, N] int32 error type from the generator
    - label          [B] int32   a_t (behaviour-cloning target)
    - subgoal_index  [B] int32   subgoal of step t (index into the episode's subgoals)
    - num_subgoals   [B] int32
    - subgoal_tokens [B, S, Ls] int32  the episode's subgoal texts (0 = pad)
    - prompt_tokens  [B, Lp] int32
    - episode, step  [B] int32   anchor ids
    - positive       Views | None  second anchor of the same episode and subgoal (stage 1)
    - sequence       SequenceBatch | None  whole packed episodes (``ModelConfig.memory``:
                     behaviour cloning on every step, see :mod:`recapa_jax.data.sequences`)
    - seq_pos        [B] int32 | None  each anchor's cell in the flattened sequence rows
    """

    action: Window
    subgoal: Window | None
    trajectory: Window | None
    negatives: dict
    neg_valid: dict
    neg_kind: jnp.ndarray
    label: jnp.ndarray
    subgoal_index: jnp.ndarray
    num_subgoals: jnp.ndarray
    subgoal_tokens: jnp.ndarray
    prompt_tokens: jnp.ndarray
    episode: jnp.ndarray
    step: jnp.ndarray
    positive: Views | None = None
    sequence: object | None = None
    seq_pos: jnp.ndarray | None = None

    @property
    def batch_size(self) -> int:
        return int(self.label.shape[0])


def zero_batch(config: ModelConfig) -> Batch:
    """An all-zero (all-valid) :class:`Batch` with the shapes a config implies: one anchor,
    one hard negative, two subgoals of 4 tokens, an 8-token prompt (what init reads)."""
    b, n, num_subgoals = 1, 1, 2

    def win(length):
        return Window(
            obs=jnp.zeros((b, length, config.obs_dim), jnp.float32),
            actions=jnp.zeros((b, length), jnp.int32),
            valid=jnp.ones((b, length), bool),
        )

    lens = config.window_lens
    views = Views(*(win(lens[lv]) if lv in lens else None for lv in LEVELS))
    return Batch(
        action=views.action,
        subgoal=views.subgoal,
        trajectory=views.trajectory,
        negatives={lv: jnp.zeros((b, n, ln), jnp.int32) for lv, ln in lens.items()},
        neg_valid={lv: jnp.ones((b, n), bool) for lv in lens},
        neg_kind=jnp.zeros((b, n), jnp.int32),
        label=jnp.zeros((b,), jnp.int32),
        subgoal_index=jnp.zeros((b,), jnp.int32),
        num_subgoals=jnp.full((b,), num_subgoals, jnp.int32),
        subgoal_tokens=jnp.ones((b, num_subgoals, 4), jnp.int32),
        prompt_tokens=jnp.ones((b, 8), jnp.int32),
        episode=jnp.zeros((b,), jnp.int32),
        step=jnp.zeros((b,), jnp.int32),
    )


# ---- rollout buffers -------------------------------------------------------------------
def append_step(window: Window, obs: jnp.ndarray, action: jnp.ndarray) -> Window:
    """Shift a right-aligned window left by one step and write a new last step.

    window [..., L]; obs [..., O]; action [...] int32 -> Window [..., L] whose last
    entry is (obs, action, valid=True). Use ``action = unknown_action`` for a step
    whose action is not chosen yet (the action-level window for :func:`action_logits`).
    """
    return Window(
        obs=jnp.concatenate([window.obs[..., 1:, :], obs[..., None, :]], axis=-2),
        actions=jnp.concatenate(
            [window.actions[..., 1:], jnp.asarray(action, jnp.int32)[..., None]], axis=-1
        ),
        valid=jnp.concatenate(
            [window.valid[..., 1:], jnp.ones((*window.valid.shape[:-1], 1), bool)], axis=-1
        ),
    )


def empty_window(length: int, obs_dim: int, unknown_action: int, batch_shape=()) -> Window:
    """An all-invalid window [*batch_shape, L] (the buffer before the first step)."""
    return Window(
        obs=jnp.zeros((*batch_shape, length, obs_dim), jnp.float32),
        actions=jnp.full((*batch_shape, length), unknown_action, jnp.int32),
        valid=jnp.zeros((*batch_shape, length), bool),
    )
