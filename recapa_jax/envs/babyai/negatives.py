"""Hard negatives of the paper's four error types over BabyAI action windows.

The same contract as the MJX suite's ``recapa_jax.data.negatives.make_hard_negatives``
(and the same kind ids, imported from there): ``neg_fn(key, actions [B, W] int32,
valid [B, W] bool, num_neg) -> (neg_actions [B, N, W] int32, neg_kind [B, N] int32)``,
jittable and vmappable (any leading dims). Each negative is the expert window with
exactly one corruption, chosen from the bot's action semantics (0 left, 1 right,
2 forward, 3 pickup, 4 drop, 5 toggle, 6 done).

Only *real* steps take part: ``valid`` and ``0 <= a < done`` (padding, ``done`` and
the model's "unknown action" id are never moved or used). Definitions:

- ``ACTION_ERROR`` (0): one real step's action replaced by a different action of the
  same class, navigation (left / right / forward) or interaction (pickup / drop /
  toggle): ``forward -> left``, ``left -> right``, ``pickup -> toggle``.
- ``TIMING_ERROR`` (1): the right action at the wrong time: one real action moved
  ``s`` steps earlier or later (``2 <= s <= MAX_SHIFT``; the actions in between shift
  by one to fill its place, e.g. ``F F F pickup -> F pickup F F``: picking up two
  steps too early; ``toggle F F -> F F toggle``: opening the door too late). The moved
  action is an interaction when the window has one that can move, else a turn, else
  any action; it differs from its neighbour towards the target and from the action at
  the target (so the change really spans s + 1 steps, not an adjacent swap), and the
  segment holds only real steps. Shifts of one step are sequence errors (below).
- ``LOGIC_ERROR`` (2): an action whose precondition cannot hold, put where the bot
  moved: a ``forward`` step (the cell ahead was free, so nothing can be picked up
  there) becomes ``pickup``; a navigation step while the hands are known to be full
  (after a pickup of the window, before its next drop) becomes ``pickup``; one while
  they are known to be empty (after a drop, before the next pickup) becomes ``drop``.
- ``SEQUENCE_ERROR`` (3): two adjacent real steps with different actions swapped
  (``left, forward -> forward, left``: the walk goes the wrong way;
  ``toggle, forward -> forward, toggle``: walking into the closed door).

Which kind a negative gets (as in the MJX suite): negative n of a window requests
kind ``(k0 + n) % 4`` (k0 drawn per window); a requested kind with no candidate falls
back to a uniformly drawn available kind, and ``neg_kind`` reports what was
generated. A window with no real step returns the expert window with ``NO_ERROR``
(-1). Positions (and the replacement action, or the shift) are drawn uniformly among
the kind's candidates. Every negative with a kind other than ``NO_ERROR`` differs
from the expert window at some real step, and invalid positions are never changed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax.envs.babyai.obs import (
    DONE,
    DROP,
    FORWARD,
    INTERACT_ACTIONS,
    LEFT,
    NAV_ACTIONS,
    NUM_ACTIONS,
    PICKUP,
    RIGHT,
)
from recapa_jax.envs.error_types import (
    ACTION_ERROR,
    KINDS,  # noqa: F401 - re-exported with the ids (the names of neg_kind)
    LOGIC_ERROR,
    NO_ERROR,
    NUM_KINDS,
    SEQUENCE_ERROR,
    TIMING_ERROR,
    move,
    window_negatives,
)

MAX_SHIFT = 3


# [NUM_ACTIONS, NUM_ACTIONS] bool: plausible wrong replacements (another of the same class)
ALTERNATIVES = np.zeros((NUM_ACTIONS, NUM_ACTIONS), bool)
for _group in (NAV_ACTIONS, INTERACT_ACTIONS):
    ALTERNATIVES[np.ix_(_group, _group)] = ~np.eye(len(_group), dtype=bool)


def _masked_choice(u, mask):
    """Index of a uniformly chosen True entry of a 1-D mask, from u ~ U[0, 1) (0 if none).

    One uniform per choice instead of ``jax.random.categorical``: the generator then
    needs a single random draw per window, which keeps its compile time small."""
    m = mask.astype(jnp.int32)
    count = m.sum()
    r = jnp.minimum(jnp.floor(u * count).astype(jnp.int32), jnp.maximum(count - 1, 0))
    hit = (jnp.cumsum(m) == r + 1) & mask
    return jnp.where(count > 0, jnp.argmax(hit), 0)


def candidates(actions, valid):
    """Where each error kind applies in one window.

    Args:
      actions: [W] int32; valid: [W] bool.
    Returns:
      dict with ``action`` [W] (positions), ``timing`` [W, W] (moves i -> j),
      ``logic`` [W] (positions) and ``logic_to`` [W] (the replacement there),
      ``sequence`` [W] (first position of the swapped pair), all bool but logic_to.
    """
    a = jnp.asarray(actions, jnp.int32)
    w = a.shape[-1]
    idx = jnp.arange(w)
    real = jnp.asarray(valid, bool) & (a >= 0) & (a < DONE)
    nav = real & (a <= FORWARD)
    inter = real & (a >= PICKUP)
    turn = real & ((a == LEFT) | (a == RIGHT))
    # timing: i -> j, 2 <= |j - i| <= MAX_SHIFT, segment all real, another action in it
    cs = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(real.astype(jnp.int32))])
    i_, j_ = idx[:, None], idx[None, :]
    lo, hi = jnp.minimum(i_, j_), jnp.maximum(i_, j_)
    all_real = (cs[hi + 1] - cs[lo]) == (hi - lo + 1)
    # the move must really span |j - i| + 1 steps (else it is an adjacent swap): a[i]
    # differs from its neighbour towards j and from a[j]
    dist = jnp.abs(j_ - i_)
    nb = jnp.where(
        j_ > i_, a[jnp.minimum(idx + 1, w - 1)][:, None], a[jnp.maximum(idx - 1, 0)][:, None]
    )
    ends_differ = (a[None, :] != a[:, None]) & (nb != a[:, None])
    timing_any = all_real & ends_differ & (dist >= 2) & (dist <= MAX_SHIFT)
    t_inter = timing_any & inter[:, None]
    t_turn = timing_any & turn[:, None]
    timing = jnp.where(t_inter.any(), t_inter, jnp.where(t_turn.any(), t_turn, timing_any))
    # logic: known hand state from the last pickup / drop strictly before i
    manip = real & ((a == PICKUP) | (a == DROP))
    last = jax.lax.cummax(jnp.where(manip, idx, -1), axis=0)
    last_before = jnp.concatenate([jnp.full(1, -1, last.dtype), last[:-1]])
    state = jnp.where(last_before >= 0, a[jnp.maximum(last_before, 0)], -1)
    full, empty = state == PICKUP, state == DROP
    fwd = real & (a == FORWARD)
    logic = fwd | (nav & (full | empty))
    logic_to = jnp.where(fwd | full, PICKUP, DROP).astype(jnp.int32)
    # sequence: adjacent different real actions
    sequence = jnp.append(real[:-1] & real[1:] & (a[:-1] != a[1:]), False)
    return dict(action=real, timing=timing, logic=logic, logic_to=logic_to, sequence=sequence)


def _one_window(key, actions, valid, num_neg: int):
    a = jnp.asarray(actions, jnp.int32)
    w = a.shape[-1]
    c = candidates(a, valid)
    avail = jnp.stack([c["action"].any(), c["timing"].any(), c["logic"].any(), c["sequence"].any()])
    u = jax.random.uniform(key, (num_neg + 1, 4))
    k0 = jnp.minimum(jnp.floor(u[0, 0] * NUM_KINDS).astype(jnp.int32), NUM_KINDS - 1)
    alt = jnp.asarray(ALTERNATIVES)

    def one(un, n):
        want = (k0 + n) % NUM_KINDS
        kind = jnp.where(avail[want], want, _masked_choice(un[0], avail))
        kind = jnp.where(avail.any(), kind, NO_ERROR)
        # action error
        pa = _masked_choice(un[1], c["action"])
        new = _masked_choice(un[2], alt[jnp.clip(a[pa], 0, NUM_ACTIONS - 1)])
        replaced = a.at[pa].set(new)
        # timing error
        flat = _masked_choice(un[1], c["timing"].reshape(-1))
        moved = move(a, flat // w, flat % w)
        # logic error
        pl = _masked_choice(un[1], c["logic"])
        illogical = a.at[pl].set(c["logic_to"][pl])
        # sequence error
        ps = _masked_choice(un[1], c["sequence"])
        swapped = move(a, ps, ps + 1)  # the pair (ps, ps + 1) swapped
        kinds = (ACTION_ERROR, TIMING_ERROR, LOGIC_ERROR, SEQUENCE_ERROR)
        out = jnp.select([kind == k for k in kinds], [replaced, moved, illogical, swapped], a)
        return out.astype(jnp.int32), kind.astype(jnp.int32)

    return jax.vmap(one)(u[1:], jnp.arange(num_neg))


def make_hard_negatives(key, actions, valid, num_neg: int):
    """Hard negatives of BabyAI action windows (the four error kinds).

    Args:
      key: PRNG key (the same key gives the same negatives).
      actions: [..., W] int32 expert action ids (BabyAI actions; other ids are not real).
      valid: [..., W] bool real steps.
      num_neg: N negatives per window (static).
    Returns:
      neg_actions [..., N, W] int32, neg_kind [..., N] int32 (ids of
      ``recapa_jax.data.negatives``: ACTION_ERROR, TIMING_ERROR, LOGIC_ERROR,
      SEQUENCE_ERROR, or NO_ERROR for a window with no real step, left unchanged).
    """
    return window_negatives(_one_window, key, actions, valid, num_neg)
