"""MJX household task suite: ``make(name, **overrides)`` returns an environment.

Registered names (each a preset of :class:`EnvConfig`; keyword overrides win):

- ``household``        horizons 1-4, four objects (the default preset)
- ``household_long``   horizons 4-12, six objects
- ``household_eval``   like ``household`` with the held-out prompt templates
- ``household_rl``     like ``household`` with shaped reward and the task in the observation
"""

from __future__ import annotations

import dataclasses

from recapa_jax.envs.config import EnvConfig
from recapa_jax.envs.household import HouseholdEnv

REGISTRY: dict[str, dict] = {
    "household": {},
    "household_long": {"min_horizon": 4, "max_horizon": 12, "num_objects": 6},
    "household_eval": {"templates": "eval"},
    "household_rl": {"shaped_reward": True, "task_in_obs": True},
}


def make_config(name: str = "household", **overrides) -> EnvConfig:
    """The :class:`EnvConfig` of a registered environment with overrides applied."""
    if name not in REGISTRY:
        raise ValueError(f"unknown environment {name!r}; registered: {sorted(REGISTRY)}")
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    kwargs = dict(REGISTRY[name])
    if "horizon" in overrides:
        h = overrides.pop("horizon")
        if not isinstance(h, int) or h < 1:
            raise ValueError(f"horizon must be a positive int (number of subgoals), got {h!r}")
        kwargs.update(min_horizon=h, max_horizon=h)
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(
            f"unknown environment option(s) {bad}; expected some of {sorted(fields)} or 'horizon'"
        )
    kwargs.update(overrides)
    if "families" in kwargs:
        kwargs["families"] = tuple(kwargs["families"])
    return EnvConfig(**kwargs)


def make(name: str = "household", **overrides) -> HouseholdEnv:
    """An unbatched, pure environment: ``reset(key)``, ``step(state, action)``."""
    return HouseholdEnv(make_config(name, **overrides))


__all__ = ["EnvConfig", "HouseholdEnv", "REGISTRY", "make", "make_config"]
