"""The paper's failure taxonomy (Appendix D), as episode-level tags.

An episode raises a flag at the first step that shows the pattern:

- ``SUBGOAL_ORDERING``  work on a subgoal whose dependencies are incomplete
                         (e.g. heating the mug before the milk is in the fridge,
                         when the prompt says "milk ... then mug");
- ``ENTITY_GROUNDING``   picking up an object no remaining subgoal is about, or
                         naming an object that is not in the scene;
- ``PREMATURE_TERMINATION``  ``done`` while subgoals remain;
- ``LOOPING``            repeating itself without progress: the household suite's
                         the same action three times in a row with no subgoal
                         completed; BabyAI's a revisited configuration (see
                         ``recapa_jax.envs.babyai.episode``);
- ``TIMEOUT``            the time limit reached (kept apart from looping: an agent
                         still exploring new states when time runs out is not looping).

A failed episode's primary tag is the flag raised earliest (ties broken in the
order above); successful episodes get ``NONE``. ``TIMEOUT`` comes last so the older
ids keep their numbers.
"""

from __future__ import annotations

import jax.numpy as jnp

SUBGOAL_ORDERING, ENTITY_GROUNDING, PREMATURE_TERMINATION, LOOPING, TIMEOUT = range(5)
TAGS = ("subgoal_ordering", "entity_grounding", "premature_termination", "looping", "timeout")
NUM_TAGS = len(TAGS)
NONE = -1
LOOP_REPEATS = 3


def primary_tag(success, flags, flag_step):
    """[..] int32 primary failure tag (-1 for success or untagged failure).

    Args:
      success: [...] bool; flags: [..., NUM_TAGS] bool; flag_step: [..., NUM_TAGS] int32.
    """
    big = jnp.iinfo(jnp.int32).max
    when = jnp.where(flags, flag_step, big)
    tag = jnp.argmin(when, axis=-1).astype(jnp.int32)
    return jnp.where(success | ~flags.any(-1), NONE, tag)
