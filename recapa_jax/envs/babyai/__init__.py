"""BabyAI (minigrid) as a ReCAPA suite: any level by its gymnasium id.

Everything BabyAI-specific sits behind this small interface:

- :func:`list_levels`, :func:`check_level`: the registered ``BabyAI-*`` ids.
- :mod:`vocab`: the fixed vocabulary of BabyAI's mission grammar, :func:`tokenize`.
- :mod:`obs`: the flat observation layout (O = 150) and the 7 actions.
- :func:`plan_instrs`: the mission's instruction tree -> ordered subgoals with
  dependencies, texts and verifier-read completion predicates.
- :class:`BotOracle`: the BabyAI bot re-planned from the agent's state, with the
  acceptable-action set; :class:`EpisodeRunner`: one labelled episode.
- :func:`generate_demos`: cached, parallel bot demonstrations as ``Episodes``.
- :class:`BabyAIVecEnv`: N episodes in worker processes with per-step labels.
- :func:`make_hard_negatives` (lazy: imports JAX): the four hard-negative kinds
  over BabyAI action windows, the ``neg_fn`` of ``recapa_jax.data.windows``.

Importing this package does not import JAX (worker processes import it).
"""

from __future__ import annotations

from recapa_jax.envs.babyai import obs, vocab
from recapa_jax.envs.babyai.demos import (
    DEFAULT_CACHE_DIR,
    BabyAIDemos,
    check_disjoint,
    demo_stats,
    episode_seeds,
    generate_demos,
)
from recapa_jax.envs.babyai.episode import TAGS, EpisodeRunner, MarkerConfig, primary_tag, tag_name
from recapa_jax.envs.babyai.levels import check_level, list_levels, make_env
from recapa_jax.envs.babyai.obs import NUM_ACTIONS, OBS_SIZE, encode_obs, one_hot_obs
from recapa_jax.envs.babyai.oracle import BotOracle, navigation_ties
from recapa_jax.envs.babyai.planner import KIND_NAMES, Plan, Subgoal, plan_instrs
from recapa_jax.envs.babyai.vec_env import BabyAIVecEnv
from recapa_jax.envs.babyai.vocab import VOCAB_SIZE, detokenize, tokenize

_LAZY = {"make_hard_negatives", "candidates"}


def __getattr__(name):
    if name in _LAZY:
        from recapa_jax.envs.babyai import negatives

        return getattr(negatives, name)
    raise AttributeError(f"module 'recapa_jax.envs.babyai' has no attribute {name!r}")


__all__ = [
    "DEFAULT_CACHE_DIR",
    "KIND_NAMES",
    "NUM_ACTIONS",
    "OBS_SIZE",
    "TAGS",
    "VOCAB_SIZE",
    "BabyAIDemos",
    "BabyAIVecEnv",
    "BotOracle",
    "EpisodeRunner",
    "MarkerConfig",
    "Plan",
    "Subgoal",
    "check_disjoint",
    "check_level",
    "demo_stats",
    "detokenize",
    "encode_obs",
    "episode_seeds",
    "generate_demos",
    "list_levels",
    "make_env",
    "make_hard_negatives",
    "navigation_ties",
    "obs",
    "one_hot_obs",
    "plan_instrs",
    "primary_tag",
    "tag_name",
    "tokenize",
    "vocab",
]
