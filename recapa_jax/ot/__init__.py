"""Optimal-transport and distribution-divergence operations on token clouds.

Both the training losses (the prompt-trajectory alignment term) and the inference
correction (the trajectory tier's consistency score) use these, so they live below
both: nothing here imports the model, the losses or the inference code.

- :func:`sinkhorn_divergence` (:mod:`.sinkhorn`): the debiased Sinkhorn divergence,
  the single entry point over OTT-JAX, the plain log-domain reference and the fused
  GPU kernel.
- :func:`kl_alignment` (:mod:`.kl`): the KL alternative of the "KL + Score-field"
  ablation.
- :func:`alignment_divergence`: one of the two by name.
"""

from __future__ import annotations

from recapa_jax.ot.kl import kl_alignment
from recapa_jax.ot.sinkhorn import sinkhorn_divergence

ALIGNMENTS = ("sinkhorn", "kl", "none")


def alignment_divergence(kind: str, x, y, a=None, b=None, *, epsilon: float, num_iters: int):
    """Debiased Sinkhorn divergence (``"sinkhorn"``) or its KL alternative (``"kl"``).

    x [..., n, d], y [..., m, d], a [..., n], b [..., m] weights (0 = padding) -> [...].
    """
    if kind == "sinkhorn":
        return sinkhorn_divergence(x, y, a, b, epsilon=epsilon, num_iters=num_iters)
    if kind == "kl":
        return kl_alignment(x, y, a, b)
    raise ValueError(f"unknown alignment {kind!r}; expected 'sinkhorn' or 'kl'")


__all__ = ["ALIGNMENTS", "alignment_divergence", "kl_alignment", "sinkhorn_divergence"]
