"""Denoising score matching (paper eq. 3) against a float64 NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.losses.score_matching import dsm_loss, perturb


def _np_dsm(score, xi, sigma, weighting, reduction):
    target = -xi / sigma[:, None] ** 2
    sq = (score - target) ** 2
    per = sq.sum(-1) if reduction == "sum" else sq.mean(-1)
    if weighting == "sigma2":
        per = per * sigma**2
    return per.mean()


@pytest.mark.parametrize("weighting", ["none", "sigma2"])
@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_matches_numpy_reference(weighting, reduction):
    rng = np.random.default_rng(1)
    b, d = 7, 4
    sigma = rng.choice([0.05, 0.1, 0.5], size=b)
    xi = sigma[:, None] * rng.normal(size=(b, d))
    score = rng.normal(size=(b, d)) * 10
    got = dsm_loss(
        jnp.asarray(score, jnp.float32),
        jnp.asarray(xi, jnp.float32),
        jnp.asarray(sigma, jnp.float32),
        weighting=weighting,
        reduction=reduction,
    )
    ref = _np_dsm(score, xi, sigma, weighting, reduction)
    np.testing.assert_allclose(float(got), ref, rtol=1e-5)


def test_exact_score_gives_zero_and_eq3_unweighted():
    xi = jnp.array([[0.1, -0.2], [0.3, 0.0]])
    sigma = jnp.array([0.1, 0.2])
    exact = -xi / sigma[:, None] ** 2
    assert float(dsm_loss(exact, xi, sigma, weighting="none", reduction="sum")) == 0.0
    # eq. 3 literally: || s + xi / sigma^2 ||^2 averaged over the batch
    s = jnp.zeros_like(xi)
    want = float(jnp.mean(jnp.sum((xi / sigma[:, None] ** 2) ** 2, -1)))
    np.testing.assert_allclose(
        float(dsm_loss(s, xi, sigma, weighting="none", reduction="sum")), want, rtol=1e-6
    )


def test_perturb_statistics():
    z = jnp.zeros((20000, 3))
    z_noisy, xi, sigma = perturb(jax.random.PRNGKey(0), z, (0.1, 0.4))
    s = np.asarray(sigma)
    np.testing.assert_allclose(np.unique(s), [0.1, 0.4], rtol=1e-6)
    assert abs((s == np.float32(0.1)).mean() - 0.5) < 0.02
    np.testing.assert_allclose(np.asarray(z_noisy), np.asarray(xi))
    for value in (0.1, 0.4):
        std = np.asarray(xi)[s == np.float32(value)].std()
        np.testing.assert_allclose(std, value, rtol=0.03)


def test_optimal_linear_score_of_a_gaussian():
    # For z ~ N(0, I) in d dims and noise sigma, the noisy density is N(0, (1 + s^2) I) and
    # the DSM minimiser is s(x) = -x / (1 + s^2); a worse scale has a higher loss.
    z = jax.random.normal(jax.random.PRNGKey(3), (40000, 2))
    sig = 0.5

    def loss(scale):
        z_noisy, xi, sigma = perturb(jax.random.PRNGKey(4), z, (sig,))
        return dsm_loss(-scale * z_noisy, xi, sigma, weighting="none", reduction="sum")

    best = 1.0 / (1.0 + sig**2)
    assert float(loss(best)) < float(loss(best * 1.2)) and float(loss(best)) < float(
        loss(best * 0.8)
    )


def test_bad_options_raise():
    x = jnp.ones((2, 3))
    with pytest.raises(ValueError, match="weighting"):
        dsm_loss(x, x, jnp.ones(2), weighting="lambda")
    with pytest.raises(ValueError, match="shapes"):
        dsm_loss(x, jnp.ones((2, 4)), jnp.ones(2))
