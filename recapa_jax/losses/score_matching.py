"""Denoising score matching (paper eq. 3).

z^l is perturbed with xi ~ N(0, sigma^2 I) and the score field regresses -xi / sigma^2::

    L = mean_i  w(sigma_i) * red_d( (s_psi(z_i + xi_i, p_i) + xi_i / sigma_i^2)^2 )

``weighting="none"`` is eq. 3 exactly (w = 1); ``weighting="sigma2"`` (default) is
Song & Ermon's lambda(sigma) = sigma^2, which balances a set of noise levels; with a
single sigma it only rescales eq. 3 by the constant sigma^2. ``reduction`` "sum" is the
squared L2 norm of eq. 3, "mean" divides it by d (a constant).
"""

from __future__ import annotations

import jax.numpy as jnp

from recapa_jax.models.score_field import perturb

__all__ = ["perturb", "dsm_loss"]

WEIGHTINGS = ("none", "sigma2")
REDUCTIONS = ("sum", "mean")


def dsm_loss(
    score: jnp.ndarray,
    noise: jnp.ndarray,
    sigma: jnp.ndarray,
    *,
    weighting: str = "sigma2",
    reduction: str = "mean",
) -> jnp.ndarray:
    """score [B, d] = s_psi(z + xi, p), noise [B, d] = xi, sigma [B] -> scalar loss."""
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting={weighting!r}; expected one of {WEIGHTINGS}")
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction={reduction!r}; expected one of {REDUCTIONS}")
    if score.shape != noise.shape or sigma.shape != score.shape[:-1]:
        raise ValueError(f"shapes score {score.shape}, noise {noise.shape}, sigma {sigma.shape}")
    target = -noise / (sigma[..., None] ** 2)
    sq = (score - target) ** 2
    per = jnp.sum(sq, axis=-1) if reduction == "sum" else jnp.mean(sq, axis=-1)
    if weighting == "sigma2":
        per = per * sigma**2
    return jnp.mean(per)
