"""Losses: InfoNCE (eq. 1), denoising score matching (eq. 3), behaviour cloning, subgoal
alignment, and L_total (``total``). The divergences behind the alignment term (Sinkhorn,
KL) live in :mod:`recapa_jax.ot`, which the inference correction uses too."""

from recapa_jax.losses.behaviour_cloning import behaviour_cloning
from recapa_jax.losses.infonce import distinct_anchor_mask, info_nce
from recapa_jax.losses.score_matching import dsm_loss, perturb
from recapa_jax.losses.subgoal_alignment import subgoal_alignment_loss
from recapa_jax.losses.total import (
    LossConfig,
    stage1_terms,
    stage2_terms,
    stage2_weights,
    total_loss,
    weighted_total,
)

__all__ = [
    "LossConfig",
    "behaviour_cloning",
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
