"""KL-divergence alignment: the "KL + Score-field" ablation's replacement for Sinkhorn.

The paper (Section 4.1) swaps the Sinkhorn divergence between ``mu`` (trajectory tokens)
and ``nu`` (prompt tokens) for a KL and finds it *more sensitive* ("strongly penalizes
minor mismatches"); it does not say how a KL between two point clouds is taken. Here:
the KL between diagonal Gaussians fitted to the two weighted clouds, per feature::

    KL = 1/2 sum_k [ (s_x,k^2 + (m_x,k - m_y,k)^2) / s_y,k^2 - 1 + log(s_y,k^2 / s_x,k^2) ]

Why: a KL between the empirical measures is infinite (disjoint supports) and one between
kernel density estimates has no closed form; the moment-matched Gaussian is the
maximum-entropy density with the clouds' first two moments, closed-form, smooth and
O((n + m) d). It keeps what distinguishes KL from OT in the ablation: dividing by the
prompt's variance makes it blow up where the prompt cloud is tight (mode-seeking,
sensitive; a softmax over mean-embedding similarities would be bounded, the *less*
sensitive loss). Direction ``KL(mu || nu)``, the roles of ``OT_eps(mu, nu)``;
``symmetric=True`` gives the Jeffreys divergence.

Weights as for the Sinkhorn divergence (zero = padding, excluded exactly); ``var_floor``
is added to every variance (a one-token prompt has variance 0); ``reduction="mean"``
averages over the d features (nats per feature: its scale does not grow with the width
and stays comparable to the Sinkhorn term under one ``lambda_sinkhorn``), ``"sum"`` is
the plain KL.
"""

from __future__ import annotations

import jax.numpy as jnp

from recapa_jax.ot.reference import prepare_inputs

__all__ = ["gaussian_moments", "kl_alignment"]


def gaussian_moments(z, w):
    """z [..., k, d], weights w [..., k] summing to 1 -> the weighted mean and (biased)
    variance, [..., d] each."""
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
    """KL between diagonal Gaussians fitted to x [..., n, d] (trajectory) and y [..., m, d]
    (prompt) under weights a [..., n], b [..., m] (module docstring) -> ``[...]`` (>= 0, 0
    iff the Gaussians coincide). ``epsilon`` and ``num_iters`` are accepted for call
    compatibility with the Sinkhorn divergence and ignored. ValueError on bad shapes or
    weights, ``var_floor <= 0`` or an unknown ``reduction``."""
    del epsilon, num_iters
    if not var_floor > 0:
        raise ValueError(f"var_floor must be > 0, got {var_floor!r}")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    p = prepare_inputs(x, y, a, b)
    mx, vx = gaussian_moments(p.x, p.a)
    my, vy = gaussian_moments(p.y, p.b)
    vx, vy = vx + var_floor, vy + var_floor
    kl = _kl_diag(mx, vx, my, vy)
    if symmetric:
        kl = kl + _kl_diag(my, vy, mx, vx)
    return jnp.mean(kl, axis=-1) if reduction == "mean" else jnp.sum(kl, axis=-1)
