"""Sliding-window segment collections T^l built from :class:`Episodes`.

A training batch is B sampled anchors (episode e, step t). For each anchor:

- **action level** ``Batch.action`` [B, Wa]: steps t-Wa+1 .. t (``Wa =
  ModelConfig.action_window_len``). Entry k holds ``obs[e, s_k]`` and ``actions[e, s_k]``
  (the action taken *at* that observation), so the last entry holds o_t and a_t.
  The action-level encoder interleaves ``[o, a]`` tokens causally and the action head
  reads the token of o_t, which has seen ``o_{t-Wa+1}, a_{t-Wa+1}, ..., a_{t-1}, o_t`` but
  **not** a_t: the behaviour-cloning label ``Batch.label = actions[e, t]`` is predicted
  from the window that ends with a_{t-1}'s step plus the current observation o_t.
  z^a is read at the a_t token (the whole state-action segment).
- **subgoal level** ``Batch.subgoal`` [B, Ns]: steps t - j*stride for j = Ns-1 .. 0
  (``Ns = subgoal_window // subgoal_stride``), state-action pairs including a_t.
- **trajectory level** ``Batch.trajectory`` [B, Tc]: the whole prefix 0..t, capped to
  the last ``Tc = trajectory_window`` steps, state-action pairs including a_t.

All windows are right-aligned: the last entry is step t, entries before the episode
start have ``valid = False``, ``obs = 0`` and ``action = ModelConfig.unknown_action``.

Hard negatives: ``neg_fn(key, actions [B, Wa], valid [B, Wa], num_neg) -> (neg_actions
[B, N, Wa], neg_kind [B, N])`` corrupts the action-level segment (the household suite's
``recapa_jax.data.negatives.make_hard_negatives`` has this signature; the synthetic
pipeline uses :func:`recapa_jax.data.synthetic.simple_hard_negatives`). The same
corrupted actions are spliced into the subgoal and trajectory windows at the same
steps, giving ``Batch.negatives[level]`` [B, N, L_level] and ``Batch.neg_valid[level]``
[B, N] (False when the negative equals the expert window at that level).

Stage 1 also needs a positive view: a second anchor t' of the same episode working on
the same subgoal (t' != t when possible), ``Batch.positive`` (:class:`Views`).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax.episodes import Episodes
from recapa_jax.models.config import LEVELS, ModelConfig
from recapa_jax.models.types import Batch, Views, Window

NegativeFn = Callable[[jax.Array, jnp.ndarray, jnp.ndarray, int], tuple[jnp.ndarray, jnp.ndarray]]


# ---- host-side checks --------------------------------------------------------------
def validate_episodes(episodes: Episodes, config: ModelConfig) -> None:
    """Loud host-side check that the data fits the model config (run once, not in jit)."""
    e, t = episodes.actions.shape
    checks = {
        "obs": (episodes.obs.shape[:2] == (e, t) and episodes.obs.ndim == 3),
        "valid": episodes.valid.shape == (e, t),
        "subgoal_index": episodes.subgoal_index.shape == (e, t),
        "subgoal_tokens": episodes.subgoal_tokens.ndim == 3
        and episodes.subgoal_tokens.shape[0] == e,
        "prompt_tokens": episodes.prompt_tokens.ndim == 2 and episodes.prompt_tokens.shape[0] == e,
    }
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"Episodes fields with inconsistent shapes: {bad} (E={e}, T={t})")
    if episodes.obs.shape[-1] != config.obs_dim:
        raise ValueError(
            f"Episodes.obs has {episodes.obs.shape[-1]} features; ModelConfig.obs_dim="
            f"{config.obs_dim}"
        )
    valid, obs = np.asarray(episodes.valid), np.asarray(episodes.obs)
    if not np.isfinite(obs[valid]).all():
        bad = np.argwhere(~np.isfinite(obs) & valid[..., None])[0]
        raise ValueError(
            f"Episodes.obs has a non-finite value at (episode, step, feature) "
            f"{tuple(int(i) for i in bad)}"
        )
    if not valid.any():
        raise ValueError("Episodes has no valid step")
    if not np.array_equal(valid, np.arange(t) < np.asarray(episodes.lengths)[:, None]):
        raise ValueError("Episodes.valid must be the prefix mask t < lengths[e]")
    va = np.asarray(episodes.actions)[valid]
    if episodes.labels is not None:
        if episodes.labels.shape != (e, t):
            raise ValueError(
                f"Episodes.labels has shape {episodes.labels.shape}, expected {(e, t)}"
            )
        va = np.concatenate([va, np.asarray(episodes.labels)[valid]])
    _check_range("actions", va, "num_actions", config.num_actions)
    for name in ("subgoal_tokens", "prompt_tokens"):
        tok = np.asarray(getattr(episodes, name))
        _check_range(f"{name} ids", tok, "vocab_size", config.vocab_size)
        if tok.shape[-1] > config.max_text_len:
            raise ValueError(
                f"Episodes.{name} length {tok.shape[-1]} > ModelConfig.max_text_len="
                f"{config.max_text_len}"
            )
    sg = np.asarray(episodes.subgoal_index)
    ns = np.asarray(episodes.num_subgoals)
    if (sg[valid] < 0).any() or (sg >= ns[:, None])[valid].any():
        raise ValueError("Episodes.subgoal_index must lie in [0, num_subgoals) on valid steps")


def _check_range(what: str, x: np.ndarray, field: str, size: int) -> None:
    if x.min() < 0 or x.max() >= size:
        raise ValueError(
            f"Episodes.{what} in [{x.min()}, {x.max()}] outside [0, ModelConfig.{field}={size})"
        )


# ---- window gathering ----------------------------------------------------------------
def gather_window(
    episodes: Episodes,
    ep: jnp.ndarray,
    t: jnp.ndarray,
    length: int,
    stride: int,
    unknown_action: int,
) -> tuple[Window, jnp.ndarray]:
    """Window of ``length`` steps ending at t. ep, t [B] -> (Window [B, L], steps [B, L])."""
    steps = t[..., None] - stride * (length - 1 - jnp.arange(length))  # may be < 0
    safe = jnp.clip(steps, 0, episodes.actions.shape[1] - 1)
    e = ep[:, None]
    valid = (steps >= 0) & episodes.valid[e, safe]
    obs = jnp.where(valid[..., None], episodes.obs[e, safe], 0.0).astype(jnp.float32)
    actions = jnp.where(valid, episodes.actions[e, safe], unknown_action).astype(jnp.int32)
    return Window(obs=obs, actions=actions, valid=valid), steps


def splice_negatives(
    window: Window, steps: jnp.ndarray, t: jnp.ndarray, neg_actions: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Put the action-level hard negatives into another level's window.

    window [B, L], steps [B, L] (absolute steps of the window), t [B],
    neg_actions [B, N, Wa] (covering steps t-Wa+1..t) ->
    (actions [B, N, L], differs [B, N] bool: the negative changes this window).
    """
    wa = neg_actions.shape[-1]
    off = steps - (t[:, None] - wa + 1)  # [B, L]
    inside = (off >= 0) & window.valid
    idx = jnp.broadcast_to(
        jnp.clip(off, 0, wa - 1)[:, None, :], (*neg_actions.shape[:2], off.shape[-1])
    )
    picked = jnp.take_along_axis(neg_actions, idx, axis=-1)
    actions = jnp.where(inside[:, None, :], picked, window.actions[:, None, :])
    differs = jnp.any(actions != window.actions[:, None, :], axis=-1)
    return actions.astype(jnp.int32), differs


def views_at(episodes: Episodes, ep, t, config: ModelConfig) -> tuple[Views, dict]:
    """The level windows of anchors (ep, t) and their absolute steps {level: [B, L]}."""
    ua, strides = config.unknown_action, {"subgoal": config.subgoal_stride}
    out = {
        lv: gather_window(episodes, ep, t, length, strides.get(lv, 1), ua)
        for lv, length in config.window_lens.items()
    }
    views = Views(**{lv: out[lv][0] if lv in out else None for lv in LEVELS})
    return views, {lv: steps for lv, (_, steps) in out.items()}


# ---- sampling --------------------------------------------------------------------------
def subgoal_boundaries(episodes: Episodes) -> jnp.ndarray:
    """Valid steps that start a subgoal (the first step of each subgoal): -> [E, T] bool."""
    sg = episodes.subgoal_index
    changed = jnp.concatenate([jnp.ones_like(sg[:, :1], bool), sg[:, 1:] != sg[:, :-1]], axis=1)
    return changed & episodes.valid


def sample_anchors(
    key: jax.Array, valid: jnp.ndarray, batch_size: int, weight: jnp.ndarray | None = None
):
    """Anchors over valid steps, uniform or proportional to ``weight`` [E, T].
    valid [E, T] -> (ep [B], t [B]) int32."""
    e, t = valid.shape
    flat = valid.reshape(-1).astype(jnp.float32)
    if weight is not None:
        flat = flat * weight.reshape(-1).astype(jnp.float32)
    idx = jax.random.choice(key, e * t, (batch_size,), replace=True, p=flat / jnp.sum(flat))
    return (idx // t).astype(jnp.int32), (idx % t).astype(jnp.int32)


def sample_positive_steps(key: jax.Array, episodes: Episodes, ep, t):
    """A second step of the same episode on the same subgoal (t itself if alone). -> [B]."""
    n_steps = episodes.actions.shape[1]
    sg = episodes.subgoal_index[ep]  # [B, T]
    same = episodes.valid[ep] & (sg == sg[jnp.arange(ep.shape[0]), t][:, None])
    same = same & (jnp.arange(n_steps)[None, :] != t[:, None])
    logits = jnp.where(same, 0.0, -jnp.inf)
    draw = jax.random.categorical(key, jnp.where(same.any(-1, keepdims=True), logits, 0.0))
    return jnp.where(same.any(-1), draw, t).astype(jnp.int32)


def batch_from_anchors(
    key: jax.Array,
    episodes: Episodes,
    ep: jnp.ndarray,
    t: jnp.ndarray,
    config: ModelConfig,
    num_negatives: int,
    neg_fn: NegativeFn | None,
    with_positive: bool = False,
) -> Batch:
    """Build the :class:`Batch` of anchors (ep [B], t [B]). Jittable (config, counts and
    neg_fn static). With ``neg_fn=None`` or ``num_negatives=0`` the negative tensors
    have N = 0."""
    k_neg, k_pos = jax.random.split(key)
    views, steps = views_at(episodes, ep, t, config)
    b = ep.shape[0]
    wa = config.action_window_len
    if neg_fn is None or num_negatives == 0:
        neg, kind = jnp.zeros((b, 0, wa), jnp.int32), jnp.zeros((b, 0), jnp.int32)
    else:
        neg, kind = neg_fn(k_neg, views.action.actions, views.action.valid, num_negatives)
        if neg.shape != (b, num_negatives, wa):
            raise ValueError(
                f"neg_fn returned neg_actions {neg.shape}, expected {(b, num_negatives, wa)}"
            )
        neg = jnp.where(views.action.valid[:, None, :], neg, views.action.actions[:, None, :])
        neg, kind = neg.astype(jnp.int32), kind.astype(jnp.int32)
    negatives, neg_valid = {}, {}
    for level, s in steps.items():  # the levels the config uses
        negatives[level], neg_valid[level] = splice_negatives(getattr(views, level), s, t, neg)
    positive = None
    if with_positive:
        t2 = sample_positive_steps(k_pos, episodes, ep, t)
        positive, _ = views_at(episodes, ep, t2, config)
    return Batch(
        action=views.action,
        subgoal=views.subgoal,
        trajectory=views.trajectory,
        negatives=negatives,
        neg_valid=neg_valid,
        neg_kind=kind,
        label=episodes.targets[ep, t].astype(jnp.int32),
        subgoal_index=episodes.subgoal_index[ep, t].astype(jnp.int32),
        num_subgoals=episodes.num_subgoals[ep].astype(jnp.int32),
        subgoal_tokens=episodes.subgoal_tokens[ep].astype(jnp.int32),
        prompt_tokens=episodes.prompt_tokens[ep].astype(jnp.int32),
        episode=ep.astype(jnp.int32),
        step=t.astype(jnp.int32),
        positive=positive,
    )


def make_batch(
    key: jax.Array,
    episodes: Episodes,
    config: ModelConfig,
    batch_size: int,
    num_negatives: int,
    neg_fn: NegativeFn | None,
    with_positive: bool = False,
    boundary_weight: float = 0.0,
) -> Batch:
    """Sample B anchors over valid steps and build their :class:`Batch`.

    Anchors are uniform over valid steps; with ``boundary_weight`` w > 0 the first step
    of each subgoal is drawn (1 + w) times as often. Those steps are where a window
    still shows the previous subgoal and the policy must switch on the text alone, and
    they are a small fraction of all steps (about one in five at horizon 1-3).
    """
    k_anchor, k_rest = jax.random.split(key)
    weight = None
    if boundary_weight:
        weight = 1.0 + boundary_weight * subgoal_boundaries(episodes).astype(jnp.float32)
    ep, t = sample_anchors(k_anchor, episodes.valid, batch_size, weight)
    return batch_from_anchors(k_rest, episodes, ep, t, config, num_negatives, neg_fn, with_positive)


def all_anchors(episodes: Episodes) -> tuple[np.ndarray, np.ndarray]:
    """Every valid (episode, step) pair, host-side: -> (ep [M], t [M]) int32."""
    ep, t = np.nonzero(np.asarray(episodes.valid))
    return ep.astype(np.int32), t.astype(np.int32)
