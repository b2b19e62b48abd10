"""Whole episodes packed into rows: the training data of a policy with episode memory.

With ``ModelConfig.memory="lstm"`` behaviour cloning reads every step of the episodes it
samples (its memory needs each step's whole prefix, and every step's features are then
computed once per epoch instead of once per window). Padding every episode to the
longest one would waste most of the work (BabyAI GoToSeq: mean 72 steps, longest 271),
so episodes are packed back to back into rows of ``R`` steps, at most ``K`` per row; the
memory resets where an episode starts.

:func:`pack_episodes` packs (first fit, seeded order), :func:`row_schedule` picks a
train step's rows (an epoch visits every row once), :func:`sequence_batch` gathers them
and :func:`sample_row_anchors` draws the window losses' anchors among their steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from recapa_jax.episodes import Episodes


@struct.dataclass
class Packing:
    ep: jnp.ndarray  # [N, R] int32 episode of each cell (-1 empty)
    t: jnp.ndarray  # [N, R] int32 step of each cell within its episode (-1 empty)
    slot: jnp.ndarray  # [N, R] int32 which of the row's episodes (0 where empty)
    slot_ep: jnp.ndarray  # [N, K] int32 the row's episodes (0 where unused: never read)


@struct.dataclass
class SequenceBatch:
    """Rows of packed episodes. Br rows of R steps, K episodes per row at most."""

    obs: jnp.ndarray  # [Br, R, O]
    targets: jnp.ndarray  # [Br, R] the expert's action (the behaviour-cloning label)
    valid: jnp.ndarray  # [Br, R] bool
    start: jnp.ndarray  # [Br, R] bool: an episode's first step (the memory resets)
    slot: jnp.ndarray  # [Br, R] which of the row's episodes
    subgoal_index: jnp.ndarray  # [Br, R] the current subgoal (markers)
    prompt_tokens: jnp.ndarray  # [Br, K, Lp]
    subgoal_tokens: jnp.ndarray  # [Br, K, S, Ls]


def pack_episodes(valid: np.ndarray, row_len: int, max_slots: int, seed: int = 0) -> Packing:
    """First-fit packing of the episodes (in a seeded random order) into rows.

    valid [E, T] bool (each episode's valid steps are a prefix) -> :class:`Packing`."""
    valid = np.asarray(valid, bool)
    lengths = valid.sum(1)
    if (lengths > row_len).any():
        raise ValueError(f"an episode of {lengths.max()} steps does not fit rows of {row_len}")
    rows: list[list[int]] = []
    free = np.zeros(len(lengths), np.int64)  # free steps per row (at most one row per episode)
    count = np.zeros(len(lengths), np.int64)  # episodes per row
    for e in np.random.default_rng(seed).permutation(len(lengths)):
        if lengths[e] == 0:
            continue
        n = len(rows)  # the first row that fits (vectorised: 10k episodes pack in a second)
        fit = np.flatnonzero((free[:n] >= lengths[e]) & (count[:n] < max_slots))
        if fit.size:
            fit = int(fit[0])
        else:
            rows.append([])
            free[n], fit = row_len, n
        rows[fit].append(int(e))
        free[fit] -= int(lengths[e])
        count[fit] += 1
    n = len(rows)
    ep = np.full((n, row_len), -1, np.int32)
    t = np.full((n, row_len), -1, np.int32)
    slot = np.zeros((n, row_len), np.int32)
    slot_ep = np.zeros((n, max_slots), np.int32)
    for i, members in enumerate(rows):
        pos = 0
        for k, e in enumerate(members):
            n_e = int(lengths[e])
            ep[i, pos : pos + n_e], t[i, pos : pos + n_e] = e, np.arange(n_e)
            slot[i, pos : pos + n_e], slot_ep[i, k] = k, e
            pos += n_e
    return Packing(ep=ep, t=t, slot=slot, slot_ep=slot_ep)


def row_schedule(key: jax.Array, step, num_rows: int, rows: int) -> jnp.ndarray:
    """The ``rows`` row ids of train step ``step``: a fresh permutation per epoch of
    ``num_rows // rows`` steps (rows past the last full step of an epoch wait for the
    next epoch's order). -> [rows] int32."""
    per_epoch = max(1, num_rows // rows)
    epoch, i = step // per_epoch, step % per_epoch
    perm = jax.random.permutation(jax.random.fold_in(key, epoch), num_rows)
    return jax.lax.dynamic_slice_in_dim(perm, i * rows, rows).astype(jnp.int32)


def sequence_batch(episodes: Episodes, packing: Packing, row_ids):
    """The :class:`SequenceBatch` of rows ``row_ids`` [Br]. Jittable."""
    ep, t = packing.ep[row_ids], packing.t[row_ids]  # [Br, R]
    valid = ep >= 0
    e, s = jnp.maximum(ep, 0), jnp.maximum(t, 0)
    slot_ep = packing.slot_ep[row_ids]  # [Br, K]
    return SequenceBatch(
        obs=jnp.where(valid[..., None], episodes.obs[e, s], 0.0).astype(jnp.float32),
        targets=episodes.targets[e, s].astype(jnp.int32),
        valid=valid,
        start=valid & (s == 0),
        slot=packing.slot[row_ids],
        subgoal_index=jnp.where(valid, episodes.subgoal_index[e, s], 0).astype(jnp.int32),
        prompt_tokens=episodes.prompt_tokens[slot_ep].astype(jnp.int32),
        subgoal_tokens=episodes.subgoal_tokens[slot_ep].astype(jnp.int32),
    )


def sample_row_anchors(key, seq: SequenceBatch, packing: Packing, row_ids, count: int, weight=0.0):
    """``count`` anchors among the rows' valid steps (a subgoal's first step drawn
    ``1 + weight`` times as often) -> (ep [B], t [B], seq_pos [B]: the cell index in the
    flattened [Br * R] rows)."""
    boundary = seq.start | jnp.concatenate(
        [jnp.zeros_like(seq.start[:, :1]), seq.subgoal_index[:, 1:] != seq.subgoal_index[:, :-1]],
        axis=1,
    )
    p = (seq.valid * (1.0 + weight * boundary)).reshape(-1)
    pos = jax.random.choice(key, p.shape[0], (count,), replace=True, p=p / p.sum())
    r = seq.valid.shape[1]
    rows = row_ids[pos // r]
    return packing.ep[rows, pos % r], packing.t[rows, pos % r], pos.astype(jnp.int32)


MAX_EPISODES_PER_ROW = 8


def packing_for(episodes: Episodes, seed: int = 0) -> Packing:
    """The packing of ``episodes`` a training run uses: rows as long as the episode
    arrays (so the longest episode fits), at most :data:`MAX_EPISODES_PER_ROW` each."""
    valid = np.asarray(episodes.valid)
    return jax.tree.map(
        jnp.asarray, pack_episodes(valid, valid.shape[1], MAX_EPISODES_PER_ROW, seed)
    )
