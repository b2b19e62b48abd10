"""BabyAI levels by their gymnasium id: listing, validation and construction.

Any registered ``BabyAI-*`` id works; nothing here (or anywhere in this package)
is specific to one level. The levels are minigrid's ``RoomGridLevel`` subclasses:
each reset samples a mission (``env.unwrapped.instrs``, a tree of
``minigrid.envs.babyai.core.verifier`` instructions) and its surface text
(``env.unwrapped.mission``).
"""

from __future__ import annotations

import contextlib
import difflib
import io

import gymnasium as gym
import minigrid  # noqa: F401  (registers the BabyAI-* ids)

PREFIX = "BabyAI-"


def list_levels() -> list[str]:
    """Sorted ids of every registered BabyAI level (``BabyAI-GoToSeq-v0``, ...)."""
    return sorted(k for k in gym.registry if k.startswith(PREFIX))


def check_level(level_id) -> str:
    """Return ``level_id`` if it is a registered BabyAI level, else raise ``ValueError``
    naming it, the closest registered ids, and how to list all of them."""
    levels = list_levels()
    if isinstance(level_id, str) and level_id in levels:
        return level_id
    close = difflib.get_close_matches(str(level_id), levels, n=5, cutoff=0.5)
    hint = f"closest matches: {close}; " if close else ""
    raise ValueError(
        f"unknown BabyAI level id {level_id!r}: {hint}"
        f"{len(levels)} levels are registered, list them with "
        f"recapa_jax.envs.babyai.list_levels()"
    )


def make_env(level_id: str):
    """The unwrapped BabyAI environment of a registered level id (not yet reset).

    The gymnasium wrappers (order enforcing, passive checker) are dropped: the bot
    and the verifier work on the unwrapped level anyway, and they cost per step.
    """
    check_level(level_id)
    env = gym.make(level_id, disable_env_checker=True).unwrapped
    if not hasattr(env, "gen_mission") or not hasattr(env, "num_navs_needed"):
        raise ValueError(
            f"{level_id} is registered but is not a BabyAI RoomGridLevel "
            f"(got {type(env).__name__}); the adapter needs its verifier instructions"
        )
    return env


def quiet_reset(env, seed: int):
    """``env.reset(seed=seed)`` with the level generator's rejection-sampling prints
    ("Sampling rejected: ...") kept off stdout. Returns the observation dict."""
    with contextlib.redirect_stdout(io.StringIO()):
        obs, _ = env.reset(seed=int(seed))
    return obs
