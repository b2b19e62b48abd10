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
import numpy as np

from recapa_jax.envs import progress, scene, skills, tasks, world
from recapa_jax.envs.world import CLEAN_P, EXAMINED_P, HOT_P


def _obj_action(verb, obj_type):
    return verb * skills.NUM_ARGS + obj_type


def _fix_action(verb, fixture):
    return verb * skills.NUM_ARGS + tasks.NUM_OBJECT_TYPES + fixture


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
    x_type = ws.obj_type[x]
    held = ws.holding
    holding_x = held == x
    loc = world.location(lay, d, held)
    near_f = world.near_fixture(lay, d)
    near_o = world.near_object(lay, d)
    opened = world.is_open(lay, d)
    closed = world.is_closed(lay, d)
    on = world.is_on(lay, d)
    props = ws.props[x]
    openable = jnp.zeros(6, bool).at[np.array(scene.OPENABLE)].set(True)

    def go_or(fixture, verb):
        return jnp.where(
            near_f[fixture], _fix_action(verb, fixture), _fix_action(skills.GOTO, fixture)
        )

    # --- getting x into the gripper -------------------------------------------
    container = jnp.where((loc[x] >= 0) & openable[jnp.maximum(loc[x], 0)], loc[x], -1)
    cont_c = jnp.maximum(container, 0)
    put_down = go_or(scene.TABLE, skills.PLACE)  # hands full of something else
    fetch = jnp.where(
        (container >= 0) & ~opened[cont_c],
        go_or(cont_c, skills.OPEN),
        jnp.where(near_o[x], _obj_action(skills.PICK, x_type), _obj_action(skills.GOTO, x_type)),
    )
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
        done_prop = props[prop]
        x_there = loc[x] == fixture
        return jnp.where(
            done_prop,
            go_or(fixture, skills.TOGGLE),  # switch it off again
            jnp.where(
                x_there,
                go_or(fixture, skills.TOGGLE),  # switch on over it (or off->on)
                jnp.where(holding_x, deliver(fixture), fetch),
            ),
        )

    clean = process(scene.SINK, CLEAN_P)
    heat = process(scene.STOVE, HOT_P)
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
    # EXAMINE: hold x at the lamp, switch on, then off
    examine = jnp.where(
        props[EXAMINED_P],
        go_or(scene.LAMP, skills.TOGGLE),
        jnp.where(holding_x, go_or(scene.LAMP, skills.TOGGLE), fetch),
    )
    # lamp already on while we arrive with x: switch it off first, then on again
    action = jnp.select(
        [
            kind == tasks.PUT,
            kind == tasks.CLEAN,
            kind == tasks.HEAT,
            kind == tasks.COOL,
            kind == tasks.EXAMINE,
        ],
        [put, clean, heat, cool, examine],
        skills.DONE,
    )
    # If the subgoal's switch-off is the next step but the fixture is already off
    # (the property was latched and the agent switched off itself), nothing is
    # left but the completion check, which happens in step; guard anyway:
    action = jnp.where(i >= S, skills.DONE, action).astype(jnp.int32)
    del on

    acceptable = jnp.zeros(skills.NUM_ACTIONS, bool).at[action].set(True)
    # the reordering: open PUT's target container before fetching the object
    alt_ok = (kind == tasks.PUT) & openable[r] & ~opened[r] & ~holding_x & ~x_in_r & (held < 0)
    alt = go_or(r, skills.OPEN)
    acceptable = acceptable.at[alt].set(acceptable[alt] | alt_ok)
    return action, acceptable, i
