"""Losses: InfoNCE (eq. 1), denoising score matching (eq. 3), behaviour cloning, subgoal
alignment, and L_total (``total``). The Sinkhorn divergence and its KL alternative live in
``recapa_jax.losses.sinkhorn`` / ``kl_alignment`` and are imported lazily, so this package
imports without them."""

from recapa_jax.losses.behaviour_cloning import behaviour_cloning
from recapa_jax.losses.infonce import distinct_anchor_mask, info_nce
from recapa_jax.losses.score_matching import denoising_score_matching, dsm_loss, perturb
from recapa_jax.losses.subgoal_alignment import subgoal_alignment_loss
from recapa_jax.losses.total import (
    ALIGNMENTS,
    LossConfig,
    alignment_divergence,
    stage1_terms,
    stage2_terms,
    stage2_weights,
    total_loss,
    weighted_total,
)

__all__ = [
    "ALIGNMENTS",
    "LossConfig",
    "alignment_divergence",
    "behaviour_cloning",
    "denoising_score_matching",
    "distinct_anchor_mask",
    "dsm_loss",
    "info_nce",
    "perturb",
    "stage1_terms",
    "stage2_terms",
    "stage2_weights",
    "subgoal_alignment_loss",
    "total_loss",
    "weighted_total",
]


def __getattr__(name):
    # Lazy access to the other helper's divergence without importing it eagerly.
    if name == "sinkhorn_divergence":
        from recapa_jax.losses.sinkhorn import sinkhorn_divergence

        return sinkhorn_divergence
    raise AttributeError(f"module 'recapa_jax.losses' has no attribute {name!r}")
