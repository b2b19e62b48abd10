"""Discrete actions and the closed-loop skill controllers that execute them.

Action space: verb x argument, plus a final ``done``::

    action = verb * NUM_ARGS + arg          for verb in GOTO..TOGGLE
    action = NUM_VERBS * NUM_ARGS           for done

Arguments are the object types (``tasks.OBJECT_TYPES``) followed by the
fixtures (``scene.FIXTURES``), so an action names *what* it acts on, as a
language agent would ("pick apple"), and the environment grounds the name.

Each action runs ``substeps`` MJX steps in one ``lax.scan``. The controller
tracks a piecewise-linear gripper path through five waypoints (rise, travel,
approach, act, retreat) with the position servos, and fires one event at the
"act" time: weld on (grasp, only if the gripper actually reached the object),
weld off (release), or a new set-point for a fixture's actuator. Whether the
action achieved anything is then read off the simulated state: a pick blocked
by a closed lid never reaches the object, an object released above a closed
drawer lands on its cover.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from recapa_jax.envs import scene, tasks, world

GOTO, PICK, PLACE, OPEN, CLOSE, TOGGLE = range(6)
VERBS = ("goto", "pick", "place", "open", "close", "toggle")
NUM_VERBS = len(VERBS)
NUM_ARGS = tasks.NUM_OBJECT_TYPES + len(scene.FIXTURES)
DONE = NUM_VERBS * NUM_ARGS
NUM_ACTIONS = DONE + 1
ARG_NAMES = tasks.OBJECT_TYPES + scene.FIXTURES


def encode(verb: int, arg: int) -> int:
    """(verb, argument index) -> action id."""
    return verb * NUM_ARGS + arg


def action_name(a: int) -> str:
    a = int(a)
    if a == DONE:
        return "done"
    if not 0 <= a < DONE:
        return f"invalid({a})"
    return f"{VERBS[a // NUM_ARGS]} {ARG_NAMES[a % NUM_ARGS]}"


def decode(action):
    """action id [] -> (verb, arg, is_done, is_valid); out of range is invalid."""
    a = jnp.asarray(action, jnp.int32)
    valid = (a >= 0) & (a < NUM_ACTIONS)
    is_done = a == DONE
    verb = jnp.where(valid & ~is_done, a // NUM_ARGS, -1)
    arg = jnp.where(valid & ~is_done, a % NUM_ARGS, -1)
    return verb, arg, is_done, valid


# Phase boundaries as fractions of the action's substeps.
_WAYPOINT_T = np.array([0.0, 0.12, 0.42, 0.72, 1.0])
HOVER = 0.14  # m above a target after goto / after a retreat


def plan(lay: world.Layout, ws: world.WorldState, verb, arg):
    """The controller plan for one action from the state at its start.

    Returns a dict with ``waypoints`` [5, 3], ``event`` (0 none, 1 grasp,
    2 release, 3 fixture set-point), ``slot`` (object slot for grasp/release),
    ``fixture`` and ``setpoint`` (fixture actuator target), ``attempt`` (the
    precondition the skill can check at its start held; otherwise the gripper
    stays put), ``goal`` [3] (where a goto must end) and ``grounded_slot`` (the
    slot of the object type ``arg`` names, -1 if none is in the scene).
    """
    d, held = ws.data, ws.holding
    g = world.gripper_pos(lay, d)
    is_obj_arg = (arg >= 0) & (arg < tasks.NUM_OBJECT_TYPES)
    fix = jnp.where(arg >= tasks.NUM_OBJECT_TYPES, arg - tasks.NUM_OBJECT_TYPES, -1)
    match = (ws.obj_type == arg) & is_obj_arg
    slot = jnp.where(match.any(), jnp.argmax(match), -1)
    slot_c, fix_c = jnp.maximum(slot, 0), jnp.maximum(fix, 0)
    attempt = _precondition(lay, ws, verb, slot, fix)

    # goto: rise, travel at safe height, descend to hover over the target
    obj = world.object_pos(lay, d)[slot_c]
    site = world.handle_site(lay, d)[fix_c]
    goal = jnp.where(
        fix >= 0, site + jnp.array([0.0, 0.0, 0.10]), obj + jnp.array([0.0, 0.0, HOVER])
    )
    up = g.at[2].set(jnp.maximum(g[2], scene.SAFE_Z))
    wp_goto = jnp.stack([g, up, goal.at[2].set(scene.SAFE_Z), goal, goal])
    # pick: slide over the object at the current height, come down onto it
    at_obj = obj.at[2].set(obj[2] + scene.GRIPPER_RADIUS + scene.OBJECT_RADIUS + 0.005)
    wp_pick = jnp.stack([g, obj.at[2].set(g[2]), at_obj, at_obj, obj.at[2].set(obj[2] + HOVER)])
    # place: over the receptacle centre, come down, let go above the surface
    top = world.support_top(d)[fix_c]
    fxy = world.fixture_xy(lay, d)[fix_c]
    at_rec = jnp.append(fxy, top + 2 * scene.OBJECT_RADIUS + scene.GRIPPER_RADIUS + 0.03)
    wp_place = jnp.stack([g, jnp.append(fxy, g[2]), at_rec, at_rec, at_rec.at[2].add(0.1)])
    wp_handle = jnp.stack([g, site.at[2].set(g[2]), site, site, site.at[2].add(0.1)])
    waypoints = jnp.select(
        [verb == GOTO, verb == PICK, verb == PLACE], [wp_goto, wp_pick, wp_place], wp_handle
    )

    open_set = jnp.where(fix == scene.FRIDGE, -scene.LID_OPEN_ANGLE, scene.COVER_TRAVEL)
    toggle_set = jnp.where(world.is_on(lay, d)[fix_c], 0.0, scene.TOGGLE_ON_ANGLE)
    event = jnp.select([verb == PICK, verb == PLACE, verb >= OPEN], [1, 2, 3], 0)
    return dict(
        waypoints=jnp.where(attempt, waypoints, jnp.stack([g] * 5)),
        event=jnp.where(attempt, event, 0),
        slot=jnp.where(verb == PLACE, held, slot),
        fixture=fix,
        setpoint=jnp.select([verb == OPEN, verb == TOGGLE], [open_set, toggle_set], 0.0),
        attempt=attempt,
        goal=goal,
        grounded_slot=slot,
    )


def _precondition(lay: world.Layout, ws: world.WorldState, verb, slot, fix):
    """[] bool: what the skill can check at its start holds: its target (object ``slot``
    or fixture ``fix``, -1 if none) within reach and able to take the verb, the hand
    empty for a pick and full for a place."""
    fix_c = jnp.maximum(fix, 0)
    near_f = world.near_fixture(lay, ws.data)[fix_c] & (fix >= 0)
    near_o = world.near_object(lay, ws.data)[jnp.maximum(slot, 0)] & (slot >= 0)
    receptacle, openable, toggleable = (
        jnp.asarray(m)[fix_c] & near_f
        for m in (scene.IS_RECEPTACLE, scene.IS_OPENABLE, scene.IS_TOGGLEABLE)
    )
    return jnp.select(
        [verb == v for v in range(NUM_VERBS)],  # GOTO .. TOGGLE
        [
            (slot >= 0) | (fix >= 0),
            near_o & (ws.holding < 0),
            receptacle & (ws.holding >= 0),
            openable,
            openable,
            toggleable,
        ],
        False,
    )


def episode_model(lay: world.Layout, mx: mjx.Model, fixture_pos) -> mjx.Model:
    """The MJX model with this episode's fixture layout ([6, 3] base positions)."""
    return mx.replace(body_pos=mx.body_pos.at[lay.fixture_body].set(fixture_pos))


def execute(lay: world.Layout, mx: mjx.Model, ws: world.WorldState, p, substeps: int):
    """Run one action's controller for ``substeps`` physics steps. -> (mjx.Data, grasped)."""
    t_w = jnp.asarray(_WAYPOINT_T * substeps)
    act_step = int(round(_WAYPOINT_T[3] * substeps))
    # fixtures get their new set-point as soon as the gripper is at the handle,
    # so a lid has the rest of the action to swing
    fixture_step = int(round(_WAYPOINT_T[2] * substeps))
    grip_act = np.arange(3)
    slot = jnp.maximum(p["slot"], 0)
    n_slots = lay.obj_qpos.shape[0]
    model = episode_model(lay, mx, ws.fixture_pos)

    def target_at(i):
        seg = jnp.clip(jnp.searchsorted(t_w, i, side="right") - 1, 0, 3)
        frac = jnp.clip((i - t_w[seg]) / (t_w[seg + 1] - t_w[seg]), 0.0, 1.0)
        return p["waypoints"][seg] * (1 - frac) + p["waypoints"][seg + 1] * frac

    def body(carry, i):
        data, grasped = carry
        ctrl = data.ctrl.at[grip_act].set(target_at(i + 1.0))
        at_event = i == act_step
        # fixture set-point
        fset = (i == fixture_step) & (p["event"] == 3)
        fc = jnp.asarray(lay.fixture_ctrl)[jnp.maximum(p["fixture"], 0)]
        ctrl = jnp.where(fset, ctrl.at[fc].set(p["setpoint"]), ctrl)
        # grasp: weld on only if the gripper has physically reached the object
        g = world.gripper_pos(lay, data)
        o = world.object_pos(lay, data)[slot]
        reached = jnp.linalg.norm(g - o - jnp.array([0.0, 0.0, scene.GRASP_DROP])) < 0.03
        do_grasp = at_event & (p["event"] == 1) & reached
        do_release = at_event & (p["event"] == 2)
        onehot = jnp.arange(n_slots) == slot
        eq = data.eq_active
        eq = jnp.where(do_grasp, eq | onehot, eq)
        eq = jnp.where(do_release, eq & ~onehot, eq)
        data = data.replace(ctrl=ctrl, eq_active=eq)
        data = mjx.step(model, data)
        return (data, grasped | do_grasp), None

    (data, grasped), _ = jax.lax.scan(
        body, (ws.data, jnp.bool_(False)), jnp.arange(substeps, dtype=jnp.float32)
    )
    return data, grasped
