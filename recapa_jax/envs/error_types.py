"""The paper's four error types of hard negatives (Appendix "Hard Negative Generation"):
the kind ids every suite's generator returns as ``neg_kind`` (the MJX suite's in
:mod:`recapa_jax.data.negatives`, BabyAI's in :mod:`recapa_jax.envs.babyai.negatives`),
and what both generators share: the batching, moving one entry."""

import jax
import jax.numpy as jnp
import numpy as np

ACTION_ERROR, TIMING_ERROR, LOGIC_ERROR, SEQUENCE_ERROR = range(4)
KINDS = ("action_error", "timing_error", "logic_error", "sequence_error")
NUM_KINDS = len(KINDS)
NO_ERROR = -1  # no corruption possible (the window is returned unchanged)


def check_num_neg(num_neg):
    if not isinstance(num_neg, (int, np.integer)) or isinstance(num_neg, bool) or num_neg < 0:
        raise ValueError(f"num_neg must be a non-negative int (static), got {num_neg!r}")


def move(a, i, j):
    """a [W, ...] with a[i] moved to position j, the entries in between shifted by one
    (j = i + 1: a swap)."""
    idx = jnp.arange(a.shape[0])
    later = jnp.where((idx >= i) & (idx < j), idx + 1, idx)  # j > i
    earlier = jnp.where((idx > j) & (idx <= i), idx - 1, idx)  # j < i
    src = jnp.where(j > i, later, earlier)
    src = jnp.where(idx == j, i, src)
    return a[src]


def per_sequence(one, key, num_neg, lead, arrays, empty):
    """``one(key, *rows)`` vmapped over the ``lead`` dims of ``arrays`` (one key each from
    ``split(key)``) -> its outputs [*lead, N, ...]; ``empty``: (shape, dtype) per output
    after ``[*lead, N]``, of the zeros returned when N = 0 or there is no sequence."""
    if num_neg == 0 or 0 in lead:
        return tuple(jnp.zeros((*lead, num_neg, *shape), dtype) for shape, dtype in empty)
    flat = [x.reshape(-1, *x.shape[len(lead) :]) for x in arrays]
    outs = jax.vmap(one)(jax.random.split(key, flat[0].shape[0]), *flat)
    return tuple(o.reshape(*lead, *o.shape[1:]) for o in outs)


def window_negatives(one_window, key, actions, valid, num_neg):
    """The ``neg_fn`` contract on windows of any leading dims: ``one_window(key, actions
    [W] int32, valid [W] bool, num_neg) -> (neg_actions [N, W], neg_kind [N])`` on each
    window, checked and batched -> ([..., N, W] int32, [..., N] int32)."""
    actions, valid = jnp.asarray(actions), jnp.asarray(valid, bool)
    check_num_neg(num_neg)
    if actions.ndim < 1 or actions.shape != valid.shape:
        raise ValueError(
            f"actions {actions.shape} and valid {valid.shape} must have the same shape [..., W]"
        )
    lead, w = actions.shape[:-1], actions.shape[-1]
    one = lambda k, x, m: one_window(k, x, m, num_neg)
    empty = (((w,), jnp.int32), ((), jnp.int32))
    return per_sequence(one, key, num_neg, lead, (actions.astype(jnp.int32), valid), empty)
