"""Three-tier inference correction (paper Section 3.4) and the ReCAPA rollout policy."""

from recapa_jax.inference.correction import (
    TIER_NAMES,
    CorrectionConfig,
    action_tier,
    subgoal_switch,
    trajectory_tier,
)
from recapa_jax.inference.policy import (
    PolicyParams,
    candidate_trajectory_scores,
    make_policy,
    policy_params,
)

__all__ = [
    "TIER_NAMES",
    "CorrectionConfig",
    "PolicyParams",
    "action_tier",
    "candidate_trajectory_scores",
    "make_policy",
    "policy_params",
    "subgoal_switch",
    "trajectory_tier",
]
