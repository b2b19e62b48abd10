"""The BabyAI observation as one flat float32 vector, and the 7 discrete actions.

Layout of ``obs [O]`` (V = ``agent_view_size``, 7 on every BabyAI level, so O = 150):

============================  ======================================================
``[0, V*V*3)``                the egocentric symbolic grid ``image[x, y, c]`` exactly as
                              minigrid returns it (shape [V, V, 3], C-order flattened:
                              index ``(x * V + y) * 3 + c``). x runs left to right across
                              the view, y from the far row to the agent's row; the agent
                              sits at ``(V // 2, V - 1)`` facing ``y = 0``. Channel 0 the
                              object id (``OBJECT_TO_IDX``: 0 unseen, 1 empty, 2 wall,
                              3 floor, 4 door, 5 key, 6 ball, 7 box, 8 goal, 9 lava,
                              10 agent), 1 the colour id (``COLOR_TO_IDX``, 0..5), 2 the
                              state (``STATE_TO_IDX``: 0 open, 1 closed, 2 locked; 0 for
                              anything but a door). The carried object also shows in the
                              agent's own cell, as minigrid draws it there.
``V*V*3``                     direction, 0..3 (0 east, 1 south, 2 west, 3 north)
``V*V*3 + 1``                 carried object id (``OBJECT_TO_IDX``; 1 = "empty": nothing)
``V*V*3 + 2``                 carried object colour id (0 when nothing is carried)
============================  ======================================================

Integer channels, not one-hot: every entry is a small exact integer stored as
float32. The grid encoder (``recapa_jax.models.grid_encoder``) embeds the ids, which
is a one-hot followed by a linear map, so nothing is lost, and a step costs 150
floats instead of 1,000 (E x T x O demonstrations stay 6.7x smaller).
:func:`one_hot_obs` expands the vector for an encoder that wants unit-scale inputs
(the MLP ``ObsEncoder``).

Actions (``MiniGridEnv.Actions``): 0 left, 1 right, 2 forward, 3 pickup, 4 drop,
5 toggle, 6 done (a no-op in BabyAI unless the episode is told otherwise).
"""

from __future__ import annotations

import numpy as np
from minigrid.core.actions import Actions
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = (int(a) for a in Actions)
NUM_ACTIONS = len(Actions)
ACTION_NAMES = tuple(a.name for a in Actions)
NAV_ACTIONS = (LEFT, RIGHT, FORWARD)
INTERACT_ACTIONS = (PICKUP, DROP, TOGGLE)

VIEW_SIZE = 7
NUM_OBJECT_IDS = len(OBJECT_TO_IDX)  # 11
NUM_COLOR_IDS = len(COLOR_TO_IDX)  # 6
NUM_STATE_IDS = len(STATE_TO_IDX)  # 3
NUM_DIRECTIONS = 4
EMPTY_ID = OBJECT_TO_IDX["empty"]


def obs_size(view_size: int = VIEW_SIZE) -> int:
    """O for a view of ``view_size`` x ``view_size`` cells (150 for 7)."""
    return view_size * view_size * 3 + 3


OBS_SIZE = obs_size()


def encode_obs(obs: dict, env) -> np.ndarray:
    """Minigrid observation dict (``image`` [V, V, 3], ``direction``) and the env (for
    the carried object) -> [O] float32 in the layout above."""
    image = np.asarray(obs["image"])
    carrying = env.carrying
    if carrying is None:
        ctype, ccol = EMPTY_ID, 0
    else:
        ctype, ccol = OBJECT_TO_IDX[carrying.type], COLOR_TO_IDX[carrying.color]
    return np.concatenate(
        [image.reshape(-1), (int(obs["direction"]), ctype, ccol)], dtype=np.float32
    )


def split_obs(obs, view_size: int = VIEW_SIZE):
    """[..., O] -> (image [..., V, V, 3], direction [...], carried_type [...],
    carried_colour [...]) as the same array type (NumPy or JAX), values unchanged."""
    n = view_size * view_size * 3
    if obs.shape[-1] != n + 3:
        raise ValueError(
            f"BabyAI observation size {obs.shape[-1]} != {n + 3} (view size {view_size})"
        )
    image = obs[..., :n].reshape(*obs.shape[:-1], view_size, view_size, 3)
    return image, obs[..., n], obs[..., n + 1], obs[..., n + 2]


def one_hot_obs(obs: np.ndarray, view_size: int = VIEW_SIZE) -> np.ndarray:
    """[..., O] integer-channel observation -> [..., V*V*20 + 4 + 11 + 6] float32 one-hot
    (object, colour, state per cell; direction; carried type; carried colour)."""
    obs = np.asarray(obs)
    image, d, ct, cc = split_obs(obs, view_size)
    image = image.astype(np.int64)

    def oh(x, n):
        return np.eye(n, dtype=np.float32)[np.asarray(x, np.int64)]

    sizes = (NUM_OBJECT_IDS, NUM_COLOR_IDS, NUM_STATE_IDS)  # channels 0, 1, 2
    cells = np.concatenate([oh(image[..., c], n) for c, n in enumerate(sizes)], axis=-1)
    cells = cells.reshape(*obs.shape[:-1], -1)
    return np.concatenate(
        [cells, oh(d, NUM_DIRECTIONS), oh(ct, NUM_OBJECT_IDS), oh(cc, NUM_COLOR_IDS)], axis=-1
    )
