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
    return skills.encode(verb, tasks.NUM_OBJECT_TYPES + fixture)


def oracle(lay: world.Layout, ws: world.WorldState):
    """-> (action [] int32, acceptable [NUM_ACTIONS] bool, subgoal [] int32)."""
    d, task, held = ws.data, ws.task, ws.holding
    i = progress.current_subgoal(task, ws.sg_done)
    S = task.kind.shape[0]
    ic = jnp.minimum(i, S - 1)
    kind, x, r = task.kind[ic], task.obj[ic], jnp.maximum(task.rec[ic], 0)
    holding_x = held == x
    loc = world.location(lay, d, held)
    near_f = world.near_fixture(lay, d)
    opened, closed = world.is_open(lay, d), world.is_closed(lay, d)
    props = ws.props[x]
    openable = jnp.asarray(scene.IS_OPENABLE)

    def go_or(fixture, verb):  # verb on the fixture within reach, else go there first
        goto = _fix_action(skills.GOTO, fixture)
        return jnp.where(near_f[fixture], _fix_action(verb, fixture), goto)

    # getting x into the gripper: out of its closed container, after putting down
    # whatever else the hand holds
    cont = jnp.maximum(loc[x], 0)
    in_shut = (loc[x] >= 0) & openable[cont] & ~opened[cont]
    pick_x = jnp.where(world.near_object(lay, d)[x], skills.PICK, skills.GOTO)
    fetch = jnp.where(in_shut, go_or(cont, skills.OPEN), skills.encode(pick_x, ws.obj_type[x]))
    fetch = jnp.where((held >= 0) & ~holding_x, go_or(scene.TABLE, skills.PLACE), fetch)

    def bring(f):  # x to receptacle f (opened first) and left there
        deliver = go_or(f, jnp.where(openable[f] & ~opened[f], skills.OPEN, skills.PLACE))
        return jnp.where(holding_x, deliver, fetch)

    # PUT(x, r): then close r
    x_in_r = loc[x] == r
    close_r = jnp.where(closed[r], _fix_action(skills.GOTO, r), go_or(r, skills.CLOSE))
    put = jnp.where(x_in_r, close_r, bring(r))

    def process(fixture, prop):  # CLEAN / HEAT: x on the fixture, switch on, switch off
        there_or_done = props[prop] | (loc[x] == fixture)
        return jnp.where(there_or_done, go_or(fixture, skills.TOGGLE), bring(fixture))

    # COOL: x in the fridge, then shut the lid (cold latches on closing)
    shut = ~opened[scene.FRIDGE] & closed[scene.FRIDGE]
    lid = go_or(scene.FRIDGE, jnp.where(shut, skills.OPEN, skills.CLOSE))
    cool = jnp.where(loc[x] == scene.FRIDGE, lid, bring(scene.FRIDGE))
    # EXAMINE: hold x at the lamp and toggle (a lamp already on goes off, then on
    # again); once examined, switch it off
    examine = jnp.where(props[EXAMINED_P] | holding_x, go_or(scene.LAMP, skills.TOGGLE), fetch)
    action = jnp.select(
        [kind == k for k in (tasks.PUT, tasks.CLEAN, tasks.HEAT, tasks.COOL, tasks.EXAMINE)],
        [put, process(scene.SINK, CLEAN_P), process(scene.STOVE, HOT_P), cool, examine],
        skills.DONE,
    )
    action = jnp.where(i >= S, skills.DONE, action).astype(jnp.int32)  # all complete

    # the reordering: open PUT's target container before fetching the object
    alt_ok = (kind == tasks.PUT) & openable[r] & ~opened[r] & ~x_in_r & (held < 0)
    ids = jnp.arange(skills.NUM_ACTIONS)
    acceptable = (ids == action) | ((ids == go_or(r, skills.OPEN)) & alt_ok)
    return action, acceptable, i
