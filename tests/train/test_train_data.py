"""Training batches from Episodes: window alignment, hard-negative splicing, positives,
rollout buffers, input validation, and the synthetic data's structure."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.data.synthetic import (
    SyntheticConfig,
    make_synthetic_episodes,
    model_config_for,
    simple_hard_negatives,
    task_structure,
)
from recapa_jax.data.windows import (
    batch_from_anchors,
    make_batch,
    sample_anchors,
    subgoal_boundaries,
    validate_episodes,
)
from recapa_jax.models import ModelConfig
from recapa_jax.models.types import append_step, empty_window

SC = SyntheticConfig()
CFG = model_config_for(
    SC, ModelConfig(action_window=3, subgoal_window=6, subgoal_stride=2, trajectory_window=12)
)


@pytest.fixture(scope="module")
def episodes():
    return make_synthetic_episodes(12, SC, seed=4)


@pytest.fixture(scope="module")
def batch(episodes):
    fn = jax.jit(
        lambda e, k: make_batch(
            k, e, CFG, 16, 3, simple_hard_negatives(SC.num_actions), with_positive=True
        )
    )
    return jax.device_get(fn(episodes, jax.random.PRNGKey(0)))


def _check_window(w, episodes, e, t, length, stride):
    obs, act = np.asarray(episodes.obs), np.asarray(episodes.actions)
    for j in range(length):
        s = t - stride * (length - 1 - j)
        if s < 0:
            assert not w.valid[j] and w.actions[j] == CFG.unknown_action and not w.obs[j].any()
        else:
            assert w.valid[j]
            np.testing.assert_array_equal(w.obs[j], obs[e, s])
            assert w.actions[j] == act[e, s]


def test_window_alignment(batch, episodes):
    for i in range(batch.batch_size):
        e, t = int(batch.episode[i]), int(batch.step[i])
        assert t < int(episodes.lengths[e])
        take = lambda w, i=i: jax.tree.map(lambda x: x[i], w)  # noqa: E731
        _check_window(take(batch.action), episodes, e, t, 3, 1)
        _check_window(take(batch.subgoal), episodes, e, t, 3, 2)
        _check_window(take(batch.trajectory), episodes, e, t, 12, 1)
        # the BC label is a_t: the action stored at the last action-window entry, which
        # the action head cannot see (tests/models/test_model_api.py)
        assert batch.label[i] == episodes.actions[e, t] == batch.action.actions[i, -1]
        assert batch.subgoal_index[i] == episodes.subgoal_index[e, t]
        np.testing.assert_array_equal(batch.subgoal_tokens[i], episodes.subgoal_tokens[e])
        np.testing.assert_array_equal(batch.prompt_tokens[i], episodes.prompt_tokens[e])


def test_hard_negatives_spliced_at_every_level(batch):
    neg = batch.negatives["action"]  # [B, N, 3]
    assert neg.shape == (16, 3, 3) and batch.neg_kind.shape == (16, 3)
    valid = batch.action.valid
    orig = batch.action.actions
    # invalid positions untouched; valid negatives differ from the expert segment
    expert = np.broadcast_to(orig[:, None], neg.shape)
    np.testing.assert_array_equal(
        np.where(valid[:, None], 0, neg), np.where(valid[:, None], 0, expert)
    )
    differs = (neg != orig[:, None]).any(-1)
    np.testing.assert_array_equal(differs, batch.neg_valid["action"])
    assert differs.mean() > 0.5
    # trajectory window: the last 3 steps carry the negative, the rest the expert actions
    tn = batch.negatives["trajectory"]
    np.testing.assert_array_equal(tn[..., -3:], neg)
    np.testing.assert_array_equal(
        tn[..., :-3], np.broadcast_to(batch.trajectory.actions[:, None, :-3], tn[..., :-3].shape)
    )
    # subgoal window (stride 2): its entries at steps t and t-2 are window positions 2, 0
    sn = batch.negatives["subgoal"]
    np.testing.assert_array_equal(sn[..., -1], neg[..., 2])
    prev = np.where(
        batch.subgoal.valid[:, None, -2], neg[..., 0], batch.subgoal.actions[:, None, -2]
    )
    np.testing.assert_array_equal(sn[..., -2], prev)


def test_positive_is_same_episode_same_subgoal(batch, episodes):
    sg = np.asarray(episodes.subgoal_index)
    pos_obs = batch.positive.action.obs[:, -1]
    obs = np.asarray(episodes.obs)
    moved = 0
    for i in range(batch.batch_size):
        e, t = int(batch.episode[i]), int(batch.step[i])
        hits = [s for s in range(int(episodes.lengths[e])) if (obs[e, s] == pos_obs[i]).all()]
        assert hits and all(sg[e, s] == sg[e, t] for s in hits)
        moved += t not in hits
    assert moved >= batch.batch_size // 2


def test_no_negatives_and_fixed_anchors(episodes):
    b = batch_from_anchors(
        jax.random.PRNGKey(0), episodes, jnp.array([0, 1]), jnp.array([0, 2]), CFG, 0, None
    )
    assert b.negatives["action"].shape == (2, 0, 3) and b.positive is None
    assert not bool(b.action.valid[0, 0]) and bool(b.action.valid[1, 0])


def test_append_step_builds_rollout_buffers(episodes):
    w = empty_window(3, SC.obs_dim, CFG.unknown_action)
    for s in range(4):
        w = append_step(w, episodes.obs[0, s], episodes.actions[0, s])
    ref = batch_from_anchors(
        jax.random.PRNGKey(0), episodes, jnp.array([0]), jnp.array([3]), CFG, 0, None
    ).action
    for a, b in zip(jax.tree.leaves(w), jax.tree.leaves(ref), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[0])


def test_validate_episodes(episodes):
    validate_episodes(episodes, CFG)
    with pytest.raises(ValueError, match="obs_dim"):
        validate_episodes(episodes, CFG.replace(obs_dim=5))
    with pytest.raises(ValueError, match="num_actions"):
        validate_episodes(episodes, CFG.replace(num_actions=2))
    with pytest.raises(ValueError, match="vocab_size"):
        validate_episodes(episodes, CFG.replace(vocab_size=4))
    bad = dataclasses.replace(episodes, obs=episodes.obs.at[1, 2, 3].set(jnp.nan))
    with pytest.raises(ValueError, match=r"non-finite value at .*\(1, 2, 3\)"):
        validate_episodes(bad, CFG)
    bad = dataclasses.replace(episodes, valid=episodes.valid.at[0, 0].set(False))
    with pytest.raises(ValueError, match="prefix mask"):
        validate_episodes(bad, CFG)


def test_synthetic_structure(episodes):
    texts, skill_len, pattern, _ = task_structure(SC)
    assert len({tuple(t) for t in texts}) == SC.num_kinds  # one text per kind
    e = 0
    n = int(episodes.num_subgoals[e])
    kinds = np.asarray(episodes.family[e, :n])
    np.testing.assert_array_equal(episodes.subgoal_tokens[e, :n], texts[kinds])
    t = 0
    p0 = SC.kind_dim
    s0 = p0 + SC.max_skill_len
    for j, k in enumerate(kinds):
        for phase in range(skill_len[k]):
            o = np.asarray(episodes.obs[e, t])
            assert o[p0 + phase] == 1.0 and episodes.subgoal_index[e, t] == j
            slot = int(np.argmax(o[s0 : s0 + SC.num_slots]))
            assert episodes.actions[e, t] == (pattern[k, phase] + slot) % SC.num_actions
            t += 1
    assert t == int(episodes.lengths[e])


def test_simple_negatives_keep_padding():
    fn = simple_hard_negatives(5)
    actions = jnp.array([[5, 5, 1, 2, 3]])
    valid = jnp.array([[False, False, True, True, True]])
    neg, kind = fn(jax.random.PRNGKey(0), actions, valid, 64)
    assert neg.shape == (1, 64, 5) and kind.shape == (1, 64)
    np.testing.assert_array_equal(neg[0, :, :2], 5)
    assert set(np.unique(kind)) == {0, 1, 2}
    assert (np.asarray(neg[0]) != np.asarray(actions)).any(-1).mean() > 0.6


def test_subgoal_boundaries_mark_each_subgoal_start(episodes):
    got = np.asarray(subgoal_boundaries(episodes))
    sg, valid = np.asarray(episodes.subgoal_index), np.asarray(episodes.valid)
    for e in range(sg.shape[0]):
        steps = np.nonzero(valid[e])[0]
        want = [t for t in steps if t == 0 or sg[e, t] != sg[e, t - 1]]
        assert list(np.nonzero(got[e])[0]) == want
        assert len(want) == len(np.unique(sg[e, steps]))  # one start per subgoal


def test_boundary_weight_oversamples_subgoal_starts(episodes):
    """Anchor frequencies match valid * (1 + w * boundary) / sum, by counting 40k draws."""
    w = 3.0
    weight = 1.0 + w * subgoal_boundaries(episodes).astype(jnp.float32)
    ep, t = jax.jit(lambda k: sample_anchors(k, episodes.valid, 40_000, weight))(
        jax.random.PRNGKey(2)
    )
    bnd = np.asarray(subgoal_boundaries(episodes))
    valid = np.asarray(episodes.valid)
    frac = bnd[np.asarray(ep), np.asarray(t)].mean()
    want = (1 + w) * bnd.sum() / (valid.sum() + w * bnd.sum())
    assert abs(frac - want) < 0.01, (frac, want)
    assert valid[np.asarray(ep), np.asarray(t)].all()
    # and make_batch forwards the weight
    b = jax.jit(lambda k: make_batch(k, episodes, CFG, 4096, 0, None, boundary_weight=w))(
        jax.random.PRNGKey(3)
    )
    frac_b = bnd[np.asarray(b.episode), np.asarray(b.step)].mean()
    assert abs(frac_b - want) < 0.03, (frac_b, want)


def test_labels_replace_the_imitation_target_but_not_the_history(episodes):
    # on-policy data: the window shows what the agent did, the label what the oracle would
    labels = (np.asarray(episodes.actions) + 1) % SC.num_actions
    eps = episodes.replace(labels=jnp.asarray(labels, jnp.int32))
    validate_episodes(eps, CFG)
    ep, t = jnp.array([0, 1, 2]), jnp.array([2, 3, 1])
    b = batch_from_anchors(jax.random.PRNGKey(0), eps, ep, t, CFG, 0, None)
    np.testing.assert_array_equal(np.asarray(b.label), labels[np.asarray(ep), np.asarray(t)])
    acts = np.asarray(episodes.actions)[np.asarray(ep), np.asarray(t)]
    np.testing.assert_array_equal(np.asarray(b.action.actions[:, -1]), acts)
    with pytest.raises(ValueError, match="labels"):
        validate_episodes(eps.replace(labels=eps.labels[:, :2]), CFG)
