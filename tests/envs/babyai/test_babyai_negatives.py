"""Hard negatives over BabyAI bot windows: shapes, kinds, each kind's definition,
every negative differs from the expert window; one jit of a vmap covers both."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from recapa_jax.data import negatives as mjx_negatives
from recapa_jax.envs.babyai import negatives as neg
from recapa_jax.envs.babyai.demos import generate_demos
from recapa_jax.envs.babyai.obs import DONE, DROP, FORWARD, PICKUP

W, N, UNKNOWN = 8, 8, 7  # window, negatives per window, the model's "no action" id


def bot_windows(num: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Right-aligned windows of bot actions ([num, W]), padded before episode starts."""
    d = generate_demos(
        "BabyAI-BossLevel-v0", 3, seeds=[4, 7, 2], num_workers=0, cache_dir=None, progress=False
    )
    ep = d.episodes
    acts, valid = [], []
    for _ in range(num):
        e = rng.integers(0, 3)
        t = rng.integers(0, int(ep.lengths[e]))
        steps = np.arange(t - W + 1, t + 1)
        ok = steps >= 0
        acts.append(np.where(ok, np.asarray(ep.actions)[e, np.maximum(steps, 0)], UNKNOWN))
        valid.append(ok)
    acts, valid = np.array(acts, np.int32), np.array(valid)
    # windows with no real step: all padding, only "done"
    acts[0], valid[0] = UNKNOWN, False
    acts[1], valid[1] = DONE, True
    return acts, valid


@pytest.fixture(scope="module")
def generated():
    rng = np.random.default_rng(0)
    acts, valid = bot_windows(2 * 96, rng)
    acts, valid = acts.reshape(2, 96, W), valid.reshape(2, 96, W)
    fn = jax.jit(jax.vmap(lambda k, a, v: neg.make_hard_negatives(k, a, v, N)))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    out, kind = fn(keys, acts, valid)
    again, kind2 = fn(keys, acts, valid)
    assert (np.asarray(again) == np.asarray(out)).all() and (
        np.asarray(kind2) == np.asarray(kind)
    ).all()
    return (
        acts.reshape(-1, W),
        valid.reshape(-1, W),
        np.asarray(out).reshape(-1, N, W),
        np.asarray(kind).reshape(-1, N),
    )


def test_kind_ids_are_the_projects():
    assert neg.KINDS == mjx_negatives.KINDS
    assert (neg.ACTION_ERROR, neg.TIMING_ERROR, neg.LOGIC_ERROR, neg.SEQUENCE_ERROR) == (
        mjx_negatives.ACTION_ERROR,
        mjx_negatives.TIMING_ERROR,
        mjx_negatives.LOGIC_ERROR,
        mjx_negatives.SEQUENCE_ERROR,
    )
    assert neg.NO_ERROR == mjx_negatives.NO_ERROR


def test_shapes_and_kinds(generated):
    acts, valid, out, kind = generated
    b = acts.shape[0]
    assert out.shape == (b, N, W) and out.dtype == np.int32
    assert kind.shape == (b, N) and kind.dtype == np.int32
    assert (kind[:2] == neg.NO_ERROR).all() and (out[:2] == acts[:2, None]).all()
    assert (kind[2:] >= 0).all()
    counts = np.bincount(kind[2:].reshape(-1), minlength=4)
    assert (counts > 0).all(), counts  # all four kinds occur on bot windows


def test_every_negative_is_one_corruption_of_its_kind(generated):
    acts, valid, out, kind = generated
    nav = {0, 1, 2}
    for i in range(2, acts.shape[0]):
        a, v = acts[i], valid[i]
        for n in range(N):
            x, k = out[i, n], kind[i, n]
            assert (x[~v] == a[~v]).all()  # padding untouched
            diff = np.flatnonzero(x != a)
            assert diff.size > 0, (a, x, k)  # differs from the expert
            assert v[diff].all() and (a[diff] < DONE).all()
            if k == neg.ACTION_ERROR:
                assert diff.size == 1
                p = diff[0]
                assert (a[p] in nav) == (x[p] in nav) and x[p] < DONE
            elif k == neg.LOGIC_ERROR:
                assert diff.size == 1
                p = diff[0]
                assert a[p] in nav and x[p] in (PICKUP, DROP)
                if a[p] != FORWARD:  # a turn: the hand state is known from the window
                    before = [s for s in a[:p][v[:p]] if s in (PICKUP, DROP)]
                    assert before and (before[-1] == PICKUP) == (x[p] == PICKUP)
            elif k == neg.SEQUENCE_ERROR:
                assert diff.size == 2 and diff[1] == diff[0] + 1
                assert x[diff[0]] == a[diff[1]] and x[diff[1]] == a[diff[0]]
            else:
                assert k == neg.TIMING_ERROR
                lo, hi = diff[0], diff[-1]
                seg_a, seg_x = a[lo : hi + 1], x[lo : hi + 1]
                assert 3 <= seg_a.size <= neg.MAX_SHIFT + 1  # not a mere adjacent swap
                rotated = (seg_x == np.roll(seg_a, 1)).all() or (seg_x == np.roll(seg_a, -1)).all()
                assert rotated, (seg_a, seg_x)


def test_timing_prefers_interactions():
    a = np.array([[2, 2, 2, 3, 1, 2, 2, 2]], np.int32)  # F F F pickup R F F F
    c = jax.jit(neg.candidates)(a[0], np.ones(W, bool))
    movers = np.flatnonzero(np.asarray(c["timing"]).any(1))
    assert movers.tolist() == [3]
    logic_to = np.asarray(c["logic_to"])
    assert np.asarray(c["logic"]).tolist() == [1, 1, 1, 0, 1, 1, 1, 1]
    assert logic_to[4] == PICKUP  # right after a pickup: hands full


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_neg"):
        neg.make_hard_negatives(
            jax.random.PRNGKey(0), np.zeros((2, 4), np.int32), np.ones((2, 4), bool), -1
        )
    with pytest.raises(ValueError, match=r"\[\.\.\., W\]"):
        neg.make_hard_negatives(
            jax.random.PRNGKey(0), np.zeros((2, 4), np.int32), np.ones((2, 3), bool), 2
        )
    a, k = neg.make_hard_negatives(
        jax.random.PRNGKey(0), np.zeros((2, 4), np.int32), np.ones((2, 4), bool), 0
    )
    assert a.shape == (2, 0, 4) and k.shape == (2, 0)
