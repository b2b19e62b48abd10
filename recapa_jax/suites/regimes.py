"""The evaluation regimes (:class:`recapa_jax.config.EvalConfig` says what each is) as
rollout perturbations, the same for every suite."""

from __future__ import annotations

from recapa_jax import rollout

REGIMES = ("clean", "injection", "markers", "low_data", "slip", "no_markers")


def perturbation_of(cfg, regime: str) -> rollout.Perturbation:
    """The base ``eval.inject_prob`` / ``inject_step``, plus ``regime``'s own."""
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
