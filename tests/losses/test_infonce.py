"""InfoNCE (paper eq. 1) against a float64 NumPy reference, and its gradient routing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.losses.infonce import distinct_anchor_mask, info_nce


def _np_info_nce(q, k, neg, neg_mask, in_batch_mask, tau, in_batch=True):
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    k = k / np.linalg.norm(k, axis=-1, keepdims=True)
    losses, wins = [], []
    for i in range(q.shape[0]):
        pos = q[i] @ k[i] / tau
        logits = [pos]
        if in_batch:
            for j in range(q.shape[0]):
                if j != i and (in_batch_mask is None or in_batch_mask[i, j]):
                    logits.append(q[i] @ k[j] / tau)
        if neg is not None:
            for m in range(neg.shape[1]):
                if neg_mask is None or neg_mask[i, m]:
                    n = neg[i, m] / np.linalg.norm(neg[i, m])
                    logits.append(q[i] @ n / tau)
        logits = np.array(logits, np.float64)
        mx = logits.max()
        losses.append(mx + np.log(np.exp(logits - mx).sum()) - pos)
        wins.append(all(pos > v for v in logits[1:]))
    return float(np.mean(losses)), float(np.mean(wins))


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    b, n, d = 6, 3, 5
    q = rng.normal(size=(b, d))
    k = q + 0.8 * rng.normal(size=(b, d))
    neg = rng.normal(size=(b, n, d))
    neg_mask = rng.random((b, n)) > 0.3
    ep = np.array([0, 0, 1, 2, 2, 3])
    st = np.array([1, 1, 4, 2, 5, 0])
    return q, k, neg, neg_mask, ep, st


@pytest.mark.parametrize("tau", [0.07, 0.5])
@pytest.mark.parametrize("in_batch", [True, False])
@pytest.mark.parametrize("use_hard", [True, False])
def test_matches_numpy_reference(data, tau, in_batch, use_hard):
    q, k, neg, neg_mask, ep, st = data
    ibm = np.asarray(distinct_anchor_mask(jnp.asarray(ep), jnp.asarray(st)))
    assert not ibm[0, 1] and ibm[0, 2]  # anchors 0 and 1 are the same (episode, step)
    loss, m = info_nce(
        jnp.asarray(q, jnp.float32),
        jnp.asarray(k, jnp.float32),
        jnp.asarray(neg, jnp.float32) if use_hard else None,
        jnp.asarray(neg_mask) if use_hard else None,
        temperature=tau,
        in_batch=in_batch,
        in_batch_mask=jnp.asarray(ibm),
    )
    ref, acc = _np_info_nce(q, k, neg if use_hard else None, neg_mask, ibm, tau, in_batch)
    np.testing.assert_allclose(float(loss), ref, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(float(m["acc"]), acc)


def test_targets_detached(data):
    q, k, neg, neg_mask, _, _ = data
    args = [jnp.asarray(x, jnp.float32) for x in (q, k, neg)]

    def f(q, k, n, stop):
        return info_nce(
            q, k, n, jnp.asarray(neg_mask), temperature=0.1, stop_gradient_targets=stop
        )[0]

    gq, gk, gn = jax.grad(f, argnums=(0, 1, 2))(*args, True)
    assert float(jnp.abs(gq).sum()) > 0
    assert float(jnp.abs(gk).sum()) == 0.0 and float(jnp.abs(gn).sum()) == 0.0
    _, gk2, gn2 = jax.grad(f, argnums=(0, 1, 2))(*args, False)
    assert float(jnp.abs(gk2).sum()) > 0 and float(jnp.abs(gn2).sum()) > 0


def test_perfect_prediction_is_low_loss():
    k = jnp.eye(4, 8)
    loss, m = info_nce(k, k, temperature=0.05)
    assert float(loss) < 1e-6 and float(m["acc"]) == 1.0


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="temperature"):
        info_nce(jnp.ones((2, 3)), jnp.ones((2, 3)), temperature=0.0)
    with pytest.raises(ValueError, match=r"\[B, d\]"):
        info_nce(jnp.ones((2, 3)), jnp.ones((2, 4)), temperature=0.1)


def test_candidate_ranking_loss_matches_a_hand_computation():
    from recapa_jax.losses.ranking import candidate_ranking_loss

    scores = jnp.array([[1.0, 0.5, 2.0, 9.0], [0.3, 0.1, -1.0, 0.0]])
    valid = jnp.array([[True, True, True, False], [True, False, True, True]])
    loss, m = candidate_ranking_loss(scores, valid, 0.5)
    row0 = np.log(np.exp(2.0) + np.exp(1.0) + np.exp(4.0)) - 2.0
    row1 = np.log(np.exp(0.6) + np.exp(-2.0) + np.exp(0.0)) - 0.6
    np.testing.assert_allclose(float(loss), (row0 + row1) / 2, rtol=1e-6)
    assert float(m["acc"]) == 0.5  # row 0: 2.0 > 1.0 loses; row 1 wins (9.0 is invalid)
    np.testing.assert_allclose(float(m["margin"]), ((1.0 - 2.0) + (0.3 - 0.0)) / 2, rtol=1e-6)
