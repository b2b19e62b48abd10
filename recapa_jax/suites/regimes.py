"""The evaluation regimes as rollout perturbations, the same for every suite (see
:class:`recapa_jax.config.EvalConfig`): ``clean`` and ``low_data`` (the base
``eval.inject_prob`` / ``inject_step`` only), ``injection`` (plus forced wrong actions
with probability ``eval.injection_prob``), ``markers`` (completion markers dropped and
delayed), ``no_markers`` (none ever reported: the agent gets the prompt and the
subgoal list, and only the subgoal tier can track progress), ``slip`` (one forced
wrong, state-changing action per episode)."""

from __future__ import annotations

from recapa_jax import rollout

REGIMES = ("clean", "injection", "markers", "low_data", "slip", "no_markers")


def perturbation_of(cfg, regime: str) -> rollout.Perturbation:
    """The perturbation of an evaluation regime: the base ``eval.inject_prob`` /
    ``inject_step``, plus the regime's own."""
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; expected one of {', '.join(REGIMES)}")
    e = cfg.eval
    inject = e.inject_prob
    drop = delay = 0.0
    slip = e.slip_window if regime == "slip" else 0
    if regime == "injection":
        inject = 1.0 - (1.0 - inject) * (1.0 - e.injection_prob)
    elif regime == "markers":
        drop, delay = e.markers_drop, e.markers_delay
    elif regime == "no_markers":  # no completion is ever reported: marker_subgoal stays 0
        drop = 1.0
    return rollout.Perturbation(
        inject_prob=inject,
        inject_step=e.inject_step,
        marker_drop=drop,
        marker_delay=delay,
        marker_delay_steps=e.markers_delay_steps,
        slip_window=slip,
    )
