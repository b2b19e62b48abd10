"""The dataset contract between the environments and the model.

An :class:`Episodes` pytree holds E expert (or agent) episodes padded to T steps.
Everything downstream (windows, hard negatives, the train step, evaluation) reads
this structure and nothing environment-specific.

Shapes (E episodes, T max steps, O observation size, S max subgoals,
Lp prompt length, Ls subgoal-text length):

- ``obs``            [E, T, O] float32  observation *before* the step's action
- ``actions``        [E, T]    int32    discrete action taken at the step
- ``valid``          [E, T]    bool     step exists (t < length)
- ``lengths``        [E]       int32    number of valid steps
- ``subgoal_index``  [E, T]    int32    subgoal the step works on (0..S-1)
- ``num_subgoals``   [E]       int32    subgoals in the episode's task (<= S)
- ``subgoal_tokens`` [E, S, Ls] int32   token ids of each subgoal's text, 0 = pad
- ``prompt_tokens``  [E, Lp]   int32    token ids of the prompt, 0 = pad
- ``family``         [E, S]    int32    task family of each subgoal (-1 = none)
- ``horizon``        [E]       int32    number of subgoals requested
- ``error_action``   [E, T]    bool     oracle label: wrong action or failed precondition
- ``error_subgoal``  [E, T]    bool     oracle label: out-of-order subgoal work or undo
- ``success``        [E]       bool     task completed at the end of the episode
- ``labels``         [E, T]    int32    optional: the action a policy should have taken at
                                        the step (the oracle's), when it differs from the
                                        action taken (on-policy data); ``None`` = ``actions``
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

# the per-step fields, [E, T, ...]: what padding to a longer T extends
STEP_FIELDS = tuple("obs actions valid subgoal_index error_action error_subgoal labels".split())


@struct.dataclass
class Episodes:
    obs: jnp.ndarray
    actions: jnp.ndarray
    valid: jnp.ndarray
    lengths: jnp.ndarray
    subgoal_index: jnp.ndarray
    num_subgoals: jnp.ndarray
    subgoal_tokens: jnp.ndarray
    prompt_tokens: jnp.ndarray
    family: jnp.ndarray
    horizon: jnp.ndarray
    error_action: jnp.ndarray
    error_subgoal: jnp.ndarray
    success: jnp.ndarray
    labels: jnp.ndarray | None = None

    @property
    def targets(self) -> jnp.ndarray:
        """[E, T] the action to imitate at each step: ``labels`` if given, else ``actions``."""
        return self.actions if self.labels is None else self.labels

    @property
    def num_episodes(self) -> int:
        return int(self.actions.shape[0])

    @property
    def max_steps(self) -> int:
        return int(self.actions.shape[1])


def concatenate(*parts: Episodes) -> Episodes:
    """The episodes of ``parts`` in one set (NumPy), each padded to the longest T: the
    padding repeats the last step's ``subgoal_index`` and is zero elsewhere (``valid``
    False). ``labels`` are kept when any part has them (``actions`` stand in for a
    part without)."""
    t = max(p.max_steps for p in parts)
    labelled = any(p.labels is not None for p in parts)

    def padded(p: Episodes) -> dict:
        fields = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
        fields = {k: np.asarray(v) for k, v in fields.items() if v is not None}
        if labelled:
            fields["labels"] = np.asarray(p.targets)
        for k in set(STEP_FIELDS) & fields.keys():
            width = [(0, 0), (0, t - p.max_steps)] + [(0, 0)] * (fields[k].ndim - 2)
            fields[k] = np.pad(
                fields[k], width, mode="edge" if k == "subgoal_index" else "constant"
            )
        return fields

    cols = [padded(p) for p in parts]
    return Episodes(**{k: np.concatenate([c[k] for c in cols]) for k in cols[0]})
