"""The closed-loop expert: a correct next action from any state.

The oracle works on the first incomplete subgoal (prompt order respects every
dependency) and reads everything from the current simulated state, so after a
perturbation it simply continues from wherever the world is. Besides its own
choice it returns the mask of *acceptable* actions: its choice, plus the one
legitimate reordering the tasks admit (opening the target container before
fetching the object). The step labels ``error_action`` against this mask.
"""

from __future__ import annotations

import jax.numpy as jnp

from recapa_jax.envs import progress, scene, skills, tasks, world
from recapa_jax.envs.world import CLEAN_P, EXAMINED_P, HOT_P


def _fix_action(verb, fixture):
    return skills.encode(verb, skills.fixture_arg(fixture))


def oracle(lay: world.Layout, ws: world.WorldState):
    """-> (action [] int32, acceptable [NUM_ACTIONS] bool, subgoal [] int32)."""
    d = ws.data
    task = ws.task
    i = progress.current_subgoal(task, ws.sg_done)
    S = task.kind.shape[0]
    ic = jnp.minimum(i, S - 1)
    kind = task.kind[ic]
    x = task.obj[ic]
    r = jnp.maximum(task.rec[ic], 0)
    held = ws.holding
    holding_x = held == x
    loc = world.location(lay, d, held)
    near_f = world.near_fixture(lay, d)
    opened = world.is_open(lay, d)
    closed = world.is_closed(lay, d)
    props = ws.props[x]
    openable = jnp.asarray(scene.IS_OPENABLE)

    def go_or(fixture, verb):  # verb on the fixture within reach, else go there first
        goto = _fix_action(skills.GOTO, fixture)
        return jnp.where(near_f[fixture], _fix_action(verb, fixture), goto)

    # --- getting x into the gripper -------------------------------------------
    container = jnp.where((loc[x] >= 0) & openable[jnp.maximum(loc[x], 0)], loc[x], -1)
    cont_c = jnp.maximum(container, 0)
    x_type = ws.obj_type[x]
    pick_x = jnp.where(
        world.near_object(lay, d)[x],
        skills.encode(skills.PICK, x_type),
        skills.encode(skills.GOTO, x_type),
    )
    fetch = jnp.where((container >= 0) & ~opened[cont_c], go_or(cont_c, skills.OPEN), pick_x)
    put_down = go_or(scene.TABLE, skills.PLACE)  # hands full of something else
    fetch = jnp.where((held >= 0) & ~holding_x, put_down, fetch)

    # --- bringing x (held) to a receptacle f and leaving it there ----------------
    def deliver(f):
        need_open = openable[f] & ~opened[f]
        return jnp.where(need_open, go_or(f, skills.OPEN), go_or(f, skills.PLACE))

    # PUT(x, r)
    x_in_r = loc[x] == r
    put = jnp.where(
        x_in_r,
        jnp.where(closed[r], _fix_action(skills.GOTO, r), go_or(r, skills.CLOSE)),
        jnp.where(holding_x, deliver(r), fetch),
    )

    # CLEAN / HEAT: put x on the fixture, switch on, switch off
    def process(fixture, prop):
        switch = go_or(fixture, skills.TOGGLE)  # on over x, or off once the property latched
        there_or_done = props[prop] | (loc[x] == fixture)
        return jnp.where(there_or_done, switch, jnp.where(holding_x, deliver(fixture), fetch))

    # COOL: x in the fridge, then shut the lid (cold latches on closing)
    x_in_fridge = loc[x] == scene.FRIDGE
    cool = jnp.where(
        x_in_fridge,
        jnp.where(
            opened[scene.FRIDGE] | ~closed[scene.FRIDGE],
            go_or(scene.FRIDGE, skills.CLOSE),
            go_or(scene.FRIDGE, skills.OPEN),
        ),
        jnp.where(holding_x, deliver(scene.FRIDGE), fetch),
    )
    # EXAMINE: hold x at the lamp and toggle (a lamp already on goes off, then on
    # again); once examined, switch it off
    lamp = go_or(scene.LAMP, skills.TOGGLE)
    examine = jnp.where(props[EXAMINED_P] | holding_x, lamp, fetch)
    action = jnp.select(
        [kind == k for k in (tasks.PUT, tasks.CLEAN, tasks.HEAT, tasks.COOL, tasks.EXAMINE)],
        [put, process(scene.SINK, CLEAN_P), process(scene.STOVE, HOT_P), cool, examine],
        skills.DONE,
    )
    action = jnp.where(i >= S, skills.DONE, action).astype(jnp.int32)  # all complete

    acceptable = jnp.zeros(skills.NUM_ACTIONS, bool).at[action].set(True)
    # the reordering: open PUT's target container before fetching the object
    alt_ok = (kind == tasks.PUT) & openable[r] & ~opened[r] & ~holding_x & ~x_in_r & (held < 0)
    alt = go_or(r, skills.OPEN)
    acceptable = acceptable.at[alt].set(acceptable[alt] | alt_ok)
    return action, acceptable, i
