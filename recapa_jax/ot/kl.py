"""KL-divergence alignment: the "KL + Score-field" ablation's replacement for Sinkhorn.

The paper's ablation (Section 4.1, Table "ablation_comparison") swaps the
Sinkhorn divergence between the trajectory-token distribution ``mu`` and the
prompt-token distribution ``nu`` for a KL divergence, and observes that it is
*more sensitive*: it "strongly penalizes minor mismatches", which helps on skewed
distributions and destabilises elsewhere. The paper does not say how a KL is
taken between two point clouds; this module's choice:

**KL between diagonal Gaussians fitted to the two weighted clouds**,
``KL(N(m_x, diag s_x^2) || N(m_y, diag s_y^2))`` with the weighted means and
variances of ``x`` (trajectory) and ``y`` (prompt), per feature::

    KL = 1/2 sum_k [ (s_x,k^2 + (m_x,k - m_y,k)^2) / s_y,k^2 - 1 + log(s_y,k^2 / s_x,k^2) ]

Why this one:

* a KL between the empirical measures themselves is infinite (disjoint supports),
  and one between kernel density estimates has no closed form; a moment-matched
  Gaussian is the maximum-entropy density with the clouds' first two moments and
  gives a closed-form, smooth, O((n + m) d) divergence - cheap next to Sinkhorn;
* it keeps what distinguishes KL from OT in the ablation: the variance ratios and
  the mean gap divided by the prompt's variance make it blow up where the prompt
  cloud is tight, i.e. it is mode-seeking and sensitive rather than geometric
  (a softmax over mean-embedding similarities, the other candidate, throws away
  the spread of the clouds and is bounded, so it would be the *less* sensitive
  loss);
* direction ``KL(mu || nu)``: trajectory relative to prompt, the same roles as
  ``OT_eps(mu, nu)``; ``symmetric=True`` gives the Jeffreys divergence instead.

Details: weights are normalised to sum 1 per problem, a zero weight excludes a
point exactly (padding); ``var_floor`` is added to every variance (a prompt of
one token has variance 0); the result is averaged over the ``d`` features
(``reduction="mean"``, nats per feature, so that its scale does not grow with the
embedding width and stays comparable to the Sinkhorn term under the same
``lambda_sinkhorn``) or summed (``reduction="sum"``, the plain KL).
"""

from __future__ import annotations

import jax.numpy as jnp

from recapa_jax.ot.reference import prepare_inputs

__all__ = ["gaussian_moments", "kl_alignment"]


def gaussian_moments(z, w):
    """Weighted per-feature mean and variance of a cloud.

    Args:
      z: ``[..., k, d]`` points; w: ``[..., k]`` weights summing to 1.

    Returns:
      ``(mean, var)``, each ``[..., d]`` (the biased, weighted variance).
    """
    z = z.astype(jnp.promote_types(z.dtype, jnp.float32))
    w = w.astype(z.dtype)[..., None]
    mean = jnp.sum(w * z, axis=-2)
    var = jnp.sum(w * jnp.square(z - mean[..., None, :]), axis=-2)
    return mean, var


def _kl_diag(m1, v1, m2, v2):
    return 0.5 * ((v1 + jnp.square(m1 - m2)) / v2 - 1.0 + jnp.log(v2) - jnp.log(v1))


def kl_alignment(
    x,
    y,
    a=None,
    b=None,
    *,
    epsilon=None,
    num_iters=None,
    var_floor: float = 1e-4,
    symmetric: bool = False,
    reduction: str = "mean",
):
    """KL divergence between diagonal Gaussians fitted to two weighted clouds.

    Args:
      x: ``[..., n, d]`` trajectory tokens; y: ``[..., m, d]`` prompt tokens
        (leading dimensions broadcast).
      a: optional ``[..., n]`` non-negative weights (0 = padded point);
        b: optional ``[..., m]``. Normalised to sum 1 per problem.
      epsilon, num_iters: accepted for call compatibility with
        :func:`recapa_jax.ot.sinkhorn.sinkhorn_divergence` and ignored.
      var_floor: added to every per-feature variance (> 0).
      symmetric: if True, ``KL(mu||nu) + KL(nu||mu)`` (Jeffreys) instead of ``KL(mu||nu)``.
      reduction: ``"mean"`` over the d features (default) or ``"sum"``.

    Returns:
      ``[...]`` divergences (>= 0; 0 iff the fitted Gaussians coincide).

    Raises:
      ValueError: bad shapes or weights (as for the Sinkhorn divergence), a
        non-positive ``var_floor`` or an unknown ``reduction``.
    """
    del epsilon, num_iters
    if not var_floor > 0:
        raise ValueError(f"var_floor must be > 0, got {var_floor!r}")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    p = prepare_inputs(x, y, a, b)
    mx, vx = gaussian_moments(p.x, p.a)
    my, vy = gaussian_moments(p.y, p.b)
    vx = vx + var_floor
    vy = vy + var_floor
    kl = _kl_diag(mx, vx, my, vy)
    if symmetric:
        kl = kl + _kl_diag(my, vy, mx, vx)
    return jnp.mean(kl, axis=-1) if reduction == "mean" else jnp.sum(kl, axis=-1)
