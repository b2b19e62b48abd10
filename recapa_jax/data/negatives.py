"""Hard negatives of the paper's four error types, generated from expert trajectories.

The paper asks GPT-4o-mini (Appendix "Hard Negative Generation") to corrupt a successful
trajectory with exactly one error of a requested type. Here rules over the household
skill semantics (``recapa_jax.envs.skills``), vectorised and jit-compatible, produce the
same four types: :func:`make_hard_negatives` on action-level windows of expert actions
(the ``neg_fn`` of ``recapa_jax.data.windows``), :func:`make_subgoal_negatives` on
subgoal sequences with their dependency DAG (``Task.deps``).

Action level
------------
An action is ``verb * NUM_ARGS + arg`` (verbs goto, pick, place, open, close, toggle;
arguments the 8 object types then the 6 fixtures). Only *real* steps take part (``valid``
and ``0 <= a < DONE``: padding, ``done`` and "unknown" never move); a *pair* is two
adjacent real steps with different ids. An action needs: its target within reach (a goto
establishes that; the expert only issues ``goto X`` when X is out of reach and acts at X
right after), an empty hand (pick) or a held object (place), an open container (pick
from / place into the fridge or drawer), a state to change (open: not open; close: not
closed). So ``a`` *enables* ``b`` when ``goto L`` -> any non-goto; ``open F`` -> ``pick o``
(the object fetched from F), ``place F``, ``close F``; ``close F`` -> ``open F``; ``pick o``
-> ``place F``; ``place F`` -> ``pick o`` (hand empty again); and ``pick o`` -> the next
place of the window when no other pick or place comes between (the goto in "pick, goto,
place"). ``b`` *threatens* ``a`` when b is a goto and a is not (a must act before
leaving), or ``a = place F``, ``b = close F``. A pair is *dependent* when the first
enables the second or the second threatens the first: in the other order one fails.

The kinds (exactly one change per negative):

- ``ACTION_ERROR`` (0): a non-goto action's argument replaced by a plausible wrong one of
  the same class, verb kept (``pick apple -> pick egg``, ``place fridge -> place drawer``,
  ``toggle sink -> toggle stove``); a goto's target only when the window has no non-goto.
- ``TIMING_ERROR`` (1): an adjacent *independent* pair swapped. In the expert data every
  adjacent pair is dependent except two patterns at F in {sink, stove}, which are the
  definition: ``place F, toggle F`` -> ``toggle F, place F`` (switch on, then put the
  object under the running faucet / on the lit burner: the property still latches,
  progress.py) and ``toggle F, pick o`` -> ``pick o, toggle F`` (take it out, then switch
  off). The task still completes, in the unnatural order (water / burner left running):
  the paper's "order subtly matters for efficiency or naturalness". This relies on expert
  data, where sink and stove start off and every switch-on is followed by the switch-off
  before anything else happens at F.
- ``LOGIC_ERROR`` (2): an ``a_i`` that enables a later action of the window (the goto
  before a pick, the open before a place, the pick before a place, ...) deleted; the
  later actions shift one step earlier and the last real action is repeated at the end
  (same length, still ending at the anchor). Replayed, the action that needed a_i fails.
- ``SEQUENCE_ERROR`` (3): an adjacent *dependent* pair reversed (``goto X, pick X ->
  pick X, goto X``; ``open F, place F -> place F, open F``): a precondition fails.

Negative n of a window requests kind ``(k0 + n) % 4`` (k0 drawn per window), so several
negatives cover the kinds evenly; a requested kind with no candidate (timing is the rare
one) falls back to a uniformly drawn available kind, and ``neg_kind`` reports what was
*generated*. A window with no real action comes back unchanged with ``NO_ERROR`` (-1)
(``windows.splice_negatives`` marks it invalid). The position is drawn uniformly among
the kind's candidates.

Subgoal level (:func:`make_subgoal_negatives`)
----------------------------------------------
On S subgoals (ids ``[S]`` or token rows ``[S, L]``), ``deps[j, i]`` = j needs i first:
``ACTION_ERROR`` replaces one subgoal by a plausible wrong one (token rows: its object
word by another object type, or in a "put" row its receptacle by another, ``put the apple
in the fridge -> ... drawer``; ids, or rows without such words: another subgoal of the
sequence); ``TIMING_ERROR`` swaps two adjacent independent subgoals (``~deps[i+1, i]``:
still a topological order); ``LOGIC_ERROR`` drops a subgoal another one depends on (the
rest shift left, the freed slot becomes padding, ``neg_valid`` False);
``SEQUENCE_ERROR`` swaps two adjacent dependent ones. Identical pairs are never swapped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax.envs import scene, skills, tasks
from recapa_jax.envs.error_types import (
    ACTION_ERROR,
    KINDS,  # noqa: F401 - re-exported with the ids (the names of neg_kind)
    LOGIC_ERROR,
    NO_ERROR,
    NUM_KINDS,
    SEQUENCE_ERROR,
    TIMING_ERROR,
    check_num_neg,
    move,
    per_sequence,
    window_negatives,
)
from recapa_jax.envs.skills import CLOSE, GOTO, OPEN, PICK, PLACE, TOGGLE

_NO = tasks.NUM_OBJECT_TYPES


def _alternatives() -> np.ndarray:
    """[NUM_VERBS, NUM_ARGS, NUM_ARGS] bool: plausible wrong arguments for (verb, arg):
    same class (object / fixture), accepted by the verb, not the argument itself."""
    acc = np.zeros((skills.NUM_VERBS, skills.NUM_ARGS), bool)  # the verb can name the arg
    acc[GOTO, :] = True
    acc[PICK, :_NO] = True
    acc[PLACE, [_NO + f for f in scene.RECEPTACLES]] = True
    acc[OPEN, [_NO + f for f in scene.OPENABLE]] = True
    acc[CLOSE, [_NO + f for f in scene.OPENABLE]] = True
    acc[TOGGLE, [_NO + f for f in scene.TOGGLEABLE]] = True
    is_obj = np.arange(skills.NUM_ARGS) < _NO
    same_class = is_obj[:, None] == is_obj[None, :]
    alt = acc[:, None, :] & same_class[None] & ~np.eye(skills.NUM_ARGS, dtype=bool)[None]
    return alt & acc[:, :, None]


ALTERNATIVES = _alternatives()
_PROCESS_ARGS = np.array([_NO + scene.SINK, _NO + scene.STOVE], np.int32)


# ---------------------------------------------------------------- action level --
def _decode(actions, valid):
    a = jnp.asarray(actions, jnp.int32)
    real = jnp.asarray(valid, bool) & (a >= 0) & (a < skills.DONE)
    verb = jnp.where(real, a // skills.NUM_ARGS, -1)
    arg = jnp.where(real, a % skills.NUM_ARGS, -1)
    return a, real, verb, arg


def _shift_left(x, fill):
    return jnp.concatenate([x[..., 1:], jnp.full_like(x[..., :1], fill)], axis=-1)


def candidates(actions, valid):
    """Where each error kind can be applied in windows of expert actions.

    Args:
      actions: [..., W] int32 action ids; valid: [..., W] bool.
    Returns:
      [..., 4, W] bool, indexed by kind: ACTION_ERROR at the action whose argument
      changes (non-goto actions, or gotos when the window has no other), TIMING_ERROR
      and SEQUENCE_ERROR at the first action of the pair (i, i+1), LOGIC_ERROR at the
      removed action. See the module docstring for the definitions.
    """
    a, real, verb, arg = _decode(actions, valid)
    vb, xb, ab = _shift_left(verb, -1), _shift_left(arg, -1), _shift_left(a, -1)
    real_b = _shift_left(real, False)
    pair = real & real_b & (a != ab)
    same = arg == xb
    enables = pair & (
        ((verb == GOTO) & (vb != GOTO))
        | ((verb == OPEN) & ((vb == PICK) | (((vb == PLACE) | (vb == CLOSE)) & same)))
        | ((verb == CLOSE) & (vb == OPEN) & same)
        | ((verb == PICK) & (vb == PLACE))
        | ((verb == PLACE) & (vb == PICK))
    )
    threatens = pair & (((vb == GOTO) & (verb != GOTO)) | ((verb == PLACE) & (vb == CLOSE) & same))
    dependent = enables | threatens
    at_process = (arg[..., None] == jnp.asarray(_PROCESS_ARGS)).any(-1)
    independent = (
        pair
        & ~dependent
        & at_process
        & (((verb == PLACE) & (vb == TOGGLE) & same) | ((verb == TOGGLE) & (vb == PICK)))
    )
    # pick -> the next place of the window, when no other pick / place comes between
    w = a.shape[-1]
    idx = jnp.arange(w)
    manip = real & ((verb == PICK) | (verb == PLACE))
    nxt = jax.lax.cummin(jnp.where(manip, idx, w), axis=manip.ndim - 1, reverse=True)
    nxt = _shift_left(nxt, w)  # first manipulation strictly after i
    nxt_verb = jnp.take_along_axis(
        jnp.concatenate([verb, jnp.full_like(verb[..., :1], -1)], -1), nxt, axis=-1
    )
    enables_later = real & (verb == PICK) & (nxt_verb == PLACE)
    logic = enables | enables_later
    has_alt = jnp.asarray(ALTERNATIVES)[jnp.maximum(verb, 0), jnp.maximum(arg, 0)].any(-1) & real
    act_main = has_alt & (verb != GOTO)
    act_goto = has_alt & (verb == GOTO)
    action = jnp.where(act_main.any(-1, keepdims=True), act_main, act_goto)
    return jnp.stack([action, independent, logic, dependent & pair], axis=-2)


def _masked_choice(key, mask):
    """Uniform index among True entries of mask [W] (0 if none)."""
    logits = jnp.where(mask, 0.0, -jnp.inf)
    return jnp.where(mask.any(), jax.random.categorical(key, jnp.where(mask.any(), logits, 0.0)), 0)


def _delete(x, i, last):
    """Remove x[i] (x [W, ...]), shift x[i+1..last] left, repeat x[last] at ``last``."""
    idx = jnp.arange(x.shape[0])
    src = jnp.where((idx >= i) & (idx < last), idx + 1, idx)
    return x[src]


def _kind_and_position(k_fb, k_pos, k0, n, cand):
    """Negative n's kind (the requested ``(k0 + n) % 4``, else a uniformly drawn available
    one, NO_ERROR when none is) and where it applies: cand [4, W] -> (kind [], pos [])."""
    avail = cand.any(-1)
    want = (k0 + n) % NUM_KINDS
    kind = jnp.where(avail[want], want, _masked_choice(k_fb, avail))
    kind = jnp.where(avail.any(), kind, NO_ERROR)
    return kind, _masked_choice(k_pos, cand[jnp.maximum(kind, 0)])


def _by_kind(kind, replaced, swapped, deleted, unchanged):
    """The corrupted sequence of the negative's kind."""
    swap = (kind == TIMING_ERROR) | (kind == SEQUENCE_ERROR)
    conditions = [kind == ACTION_ERROR, swap, kind == LOGIC_ERROR]
    return jnp.select(conditions, [replaced, swapped, deleted], unchanged)


def _one_window(key, actions, valid, num_neg: int):
    a, real, verb, arg = _decode(actions, valid)
    cand = candidates(actions, valid)  # [4, W]
    w = a.shape[-1]
    last = jnp.max(jnp.where(real, jnp.arange(w), -1))
    k0_key, key = jax.random.split(key)
    k0 = jax.random.randint(k0_key, (), 0, NUM_KINDS)

    def one(k, n):
        k_fb, k_pos, k_arg = jax.random.split(k, 3)
        kind, pos = _kind_and_position(k_fb, k_pos, k0, n, cand)
        v, x = jnp.maximum(verb[pos], 0), jnp.maximum(arg[pos], 0)
        new_arg = _masked_choice(k_arg, jnp.asarray(ALTERNATIVES)[v, x])
        replaced = a.at[pos].set(v * skills.NUM_ARGS + new_arg)
        out = _by_kind(kind, replaced, move(a, pos, pos + 1), _delete(a, pos, last), a)
        return out.astype(jnp.int32), kind.astype(jnp.int32)

    keys = jax.random.split(key, num_neg)
    return jax.vmap(one)(keys, jnp.arange(num_neg))


def make_hard_negatives(key, actions, valid, num_neg: int):
    """Hard negatives of action-level windows of expert actions (the four error kinds).

    Args:
      key: PRNG key (the same key gives the same negatives).
      actions: [..., W] int32 expert action ids (``skills`` encoding).
      valid: [..., W] bool real steps (padding before the episode start is invalid).
      num_neg: N negatives per window (static).
    Returns:
      neg_actions [..., N, W] int32 (invalid positions keep the input's value),
      neg_kind [..., N] int32 in {ACTION_ERROR, TIMING_ERROR, LOGIC_ERROR,
      SEQUENCE_ERROR}, or NO_ERROR (-1) for a window with no real action (unchanged).
    Jittable and vmappable; see the module docstring for the definitions.
    """
    return window_negatives(_one_window, key, actions, valid, num_neg)


# --------------------------------------------------------------- subgoal level --
_OBJ_TOKENS = np.asarray(tasks.OBJ_TOKEN, np.int32)
_PUT_REC_TOKENS = np.asarray(tasks.REC_TOKEN, np.int32)[list(scene.RECEPTACLES)]
_PUT_WORD = tasks.WORD_ID["put"]
# the words an action error may put in place of an object / receptacle word (-1: padding)
_WIDTH = max(len(_OBJ_TOKENS), len(_PUT_REC_TOKENS))
_OBJ_POOL = np.pad(_OBJ_TOKENS, (0, _WIDTH - len(_OBJ_TOKENS)), constant_values=-1)
_REC_POOL = np.pad(_PUT_REC_TOKENS, (0, _WIDTH - len(_PUT_REC_TOKENS)), constant_values=-1)


def _sub_one(key, seq, deps, valid, num_neg: int, pad_value):
    """One sequence: seq [S] or [S, L], deps [S, S], valid [S]."""
    rows = seq.ndim == 2
    s = valid.shape[0]
    idx = jnp.arange(s)
    flat = seq.reshape(s, -1)
    nxt = jnp.concatenate([flat[1:], flat[:1]], axis=0)
    differs_next = jnp.any(flat != nxt, axis=-1) & (idx < s - 1)
    valid_next = jnp.concatenate([valid[1:], jnp.zeros(1, bool)])
    pair = valid & valid_next & differs_next
    dep_next = deps[jnp.minimum(idx + 1, s - 1), idx] & (idx < s - 1)
    timing = pair & ~dep_next
    sequence = pair & dep_next
    logic = valid & (deps & valid[:, None]).any(0)
    other = valid[None, :] & valid[:, None] & jnp.any(flat[:, None, :] != flat[None, :, :], -1)
    if rows:
        is_obj = (seq[..., None] == jnp.asarray(_OBJ_TOKENS)).any(-1)
        is_rec = (seq[..., None] == jnp.asarray(_PUT_REC_TOKENS)).any(-1)
        is_rec = is_rec & (seq == _PUT_WORD).any(-1, keepdims=True)
        tok_cand = (is_obj | is_rec) & valid[:, None]  # [S, L]
        action = tok_cand.any(-1) | other.any(-1)
    else:
        tok_cand = None
        action = other.any(-1)
    cand = jnp.stack([action, timing, logic, sequence])
    last = jnp.max(jnp.where(valid, idx, -1))
    k0_key, key = jax.random.split(key)
    k0 = jax.random.randint(k0_key, (), 0, NUM_KINDS)

    def one(k, n):
        k_fb, k_pos, k_src, k_tok, k_new = jax.random.split(k, 5)
        kind, pos = _kind_and_position(k_fb, k_pos, k0, n, cand)
        # action error: copy another subgoal, or (rows) substitute one word
        src = _masked_choice(k_src, other[pos])
        replaced = seq.at[pos].set(seq[src])
        if rows:
            col = _masked_choice(k_tok, tok_cand[pos])
            tok = seq[pos, col]
            obj_word = (tok == jnp.asarray(_OBJ_TOKENS)).any()
            pool = jnp.where(obj_word, jnp.asarray(_OBJ_POOL), jnp.asarray(_REC_POOL))
            new_tok = pool[_masked_choice(k_new, (pool >= 0) & (pool != tok))]
            by_word = seq.at[pos, col].set(new_tok)
            replaced = jnp.where(tok_cand[pos].any(), by_word, replaced)
        drop_last = idx == last
        pad = jnp.asarray(pad_value, seq.dtype)
        deleted = _delete(seq, pos, last)
        deleted = jnp.where(drop_last.reshape((s,) + (1,) * (seq.ndim - 1)), pad, deleted)
        out = _by_kind(kind, replaced, move(seq, pos, pos + 1), deleted, seq)
        out_valid = jnp.where(kind == LOGIC_ERROR, valid & ~drop_last, valid)
        return out, out_valid, kind.astype(jnp.int32)

    keys = jax.random.split(key, num_neg)
    return jax.vmap(one)(keys, jnp.arange(num_neg))


def make_subgoal_negatives(key, subgoal_seq, deps, valid, num_neg: int, pad_value: int = 0):
    """Hard negatives of subgoal sequences (the four error kinds at the subgoal level).

    Args:
      key: PRNG key.
      subgoal_seq: [..., S] int subgoal ids, or [..., S, L] int token rows
        (``Task.subgoal_tokens``: words of the project vocabulary).
      deps: [..., S, S] bool, ``deps[j, i]`` = subgoal j needs subgoal i first.
      valid: [..., S] bool real subgoals.
      num_neg: N negatives per sequence (static).
      pad_value: content of the slot a logic error frees.
    Returns:
      neg_seq [..., N, S(, L)] (input dtype), neg_valid [..., N, S] bool,
      neg_kind [..., N] int32 (NO_ERROR where nothing applies: the input unchanged).
    """
    seq = jnp.asarray(subgoal_seq)
    deps = jnp.asarray(deps, bool)
    valid = jnp.asarray(valid, bool)
    check_num_neg(num_neg)
    if valid.ndim < 1 or deps.shape != (*valid.shape, valid.shape[-1]):
        raise ValueError(f"deps {deps.shape} must be [..., S, S] for valid {valid.shape}")
    if seq.shape[: valid.ndim] != valid.shape or seq.ndim not in (valid.ndim, valid.ndim + 1):
        raise ValueError(
            f"subgoal_seq {seq.shape} must be [..., S] or [..., S, L] for valid {valid.shape}"
        )
    lead, s = valid.shape[:-1], valid.shape[-1]
    one = lambda k, x, d, m: _sub_one(k, x, d, m, num_neg, pad_value)
    empty = (((s, *seq.shape[valid.ndim :]), seq.dtype), ((s,), bool), ((), jnp.int32))
    return per_sequence(one, key, num_neg, lead, (seq, deps, valid), empty)
