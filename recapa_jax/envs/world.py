"""The world state of one environment and the physical queries on it.

Every predicate here reads the simulated MJX state (body positions, joint
angles, the active weld): whether an object is "in the fridge" is where its
body is, whether the fridge is "closed" is the lid's hinge angle.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from recapa_jax.envs import scene
from recapa_jax.envs.task_sampling import Task

# Object properties latched by physical events (see progress.latch_properties).
CLEAN_P, HOT_P, COLD_P, EXAMINED_P = range(4)
NUM_PROPS = 4


@struct.dataclass
class WorldState:
    """Everything that changes during an episode (brax's ``pipeline_state``).

    Keeping the task and the latches here (not in ``info``) means brax's
    auto-reset wrapper, which restores ``pipeline_state`` and ``obs``, resets
    the whole episode correctly. Shapes: N object slots, S subgoals.

    - ``data``      mjx.Data
    - ``fixture_pos`` [6, 3] float32 body position of each fixture base (the layout)
    - ``obj_type``  [N] int32 object type per slot (-1 empty)
    - ``props``     [N, 4] bool clean / hot / cold / examined
    - ``holding``   [] int32 slot held by the gripper (-1 none)
    - ``task``      Task
    - ``sg_done``   [S] bool latched subgoal completion
    - ``t``         [] int32 steps taken
    - ``ended``     [] bool episode over (success, premature done, or time limit)
    - ``success``   [] bool
    - ``flags``     [5] bool failure-taxonomy events seen (see taxonomy.py)
    - ``flag_step`` [5] int32 first step each flag was raised (-1 never)
    - ``last_action``, ``repeat`` [] int32 for loop detection
    """

    data: mjx.Data
    fixture_pos: jax.Array
    obj_type: jax.Array
    props: jax.Array
    holding: jax.Array
    task: Task
    sg_done: jax.Array
    t: jax.Array
    ended: jax.Array
    success: jax.Array
    flags: jax.Array
    flag_step: jax.Array
    last_action: jax.Array
    repeat: jax.Array


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static indices into the compiled model (numpy ints, resolved by name)."""

    gripper_qpos: np.ndarray  # [3]
    fixture_qpos: np.ndarray  # [6] qpos index of each fixture's joint (-1: none)
    obj_qpos: np.ndarray  # [N, 3]
    obj_park: np.ndarray  # [N, 3] body position at qpos 0 (parking spot)
    gripper_body: int
    fixture_ctrl: np.ndarray  # [6] actuator index per fixture (-1: none)
    fixture_body: np.ndarray  # [6] body id of each fixture base

    @staticmethod
    def from_model(m: mujoco.MjModel, num_slots: int) -> Layout:
        def jq(name):
            return int(m.jnt_qposadr[m.joint(name).id])

        joints, fixtures = scene.JOINTS, range(len(scene.FIXTURES))
        fq = np.array([jq(joints[f].name) if f in joints else -1 for f in fixtures], np.int32)
        fc = [m.actuator(f"act_{scene.FIXTURES[f]}").id if f in joints else -1 for f in fixtures]
        oq = np.array(
            [[jq(f"obj{i}_{a}") for a in "xyz"] for i in range(num_slots)], dtype=np.int32
        )
        park = np.array([m.body(f"obj{i}").pos for i in range(num_slots)], dtype=np.float32)
        return Layout(
            gripper_qpos=np.array([jq("grip_x"), jq("grip_y"), jq("grip_z")], dtype=np.int32),
            fixture_qpos=fq,
            obj_qpos=oq,
            obj_park=park,
            gripper_body=int(m.body("gripper").id),
            fixture_ctrl=np.array(fc, np.int32),
            fixture_body=np.array([m.body(f).id for f in scene.FIXTURES], dtype=np.int32),
        )


# ------------------------------------------------------------------ queries --
def gripper_pos(lay: Layout, data: mjx.Data) -> jax.Array:
    """[3] gripper centre (the gripper body sits at the world origin at qpos 0)."""
    return data.qpos[lay.gripper_qpos]


def object_pos(lay: Layout, data: mjx.Data) -> jax.Array:
    """[N, 3] object centres."""
    return jnp.asarray(lay.obj_park) + data.qpos[lay.obj_qpos]


def fixture_xy(lay: Layout, data: mjx.Data) -> jax.Array:
    """[6, 2] fixture base positions (per-episode body positions, set at reset)."""
    return data.xpos[lay.fixture_body, :2]


def fixture_joint(lay: Layout, data: mjx.Data) -> jax.Array:
    """[6] joint value of each fixture (0 for the table, which has none)."""
    q = data.qpos[jnp.maximum(jnp.asarray(lay.fixture_qpos), 0)]
    return jnp.where(jnp.asarray(lay.fixture_qpos) >= 0, q, 0.0)


_IS_FRIDGE, _IS_DRAWER = (np.arange(6) == f for f in (scene.FRIDGE, scene.DRAWER))


def is_open(lay: Layout, data: mjx.Data) -> jax.Array:
    """[6] bool: fridge lid / drawer cover open far enough to pass an object."""
    q = fixture_joint(lay, data)
    return (_IS_FRIDGE & (q < -1.2)) | (_IS_DRAWER & (q > 0.2))


def is_closed(lay: Layout, data: mjx.Data) -> jax.Array:
    """[6] bool: lid / cover shut (True for fixtures that do not open)."""
    q = fixture_joint(lay, data)
    return jnp.where(_IS_FRIDGE, q > -0.12, jnp.where(_IS_DRAWER, q < 0.04, True))


def is_on(lay: Layout, data: mjx.Data) -> jax.Array:
    """[6] bool: faucet / knob / lamp switched on (False for the others)."""
    q = fixture_joint(lay, data)
    return (q > 0.6) & jnp.asarray(scene.IS_TOGGLEABLE)


def support_top(data: mjx.Data) -> jax.Array:
    """[6] world height of each receptacle's resting surface (lamp: 0)."""
    # + 0.0 * time: a traced value, not a constant XLA folds into the sums that use it
    # (that would round differently: the physics must stay bit-identical)
    return jnp.asarray(scene.SUPPORT_TOP_Z) + 0.0 * data.time


def in_receptacle(lay: Layout, data: mjx.Data, holding) -> jax.Array:
    """[N, 6] bool: object n rests inside / on receptacle f (and is not held)."""
    p = object_pos(lay, data)
    xy = fixture_xy(lay, data)
    d = jnp.linalg.norm(p[:, None, :2] - xy[None, :, :2], axis=-1)
    top = support_top(data)
    z_rel = p[:, None, 2] - top[None, :] - scene.OBJECT_RADIUS
    inside = (d < scene.SUPPORT_RADIUS + 0.01) & (z_rel > -0.03) & (z_rel < 0.04)
    held = jnp.arange(p.shape[0]) == holding
    return inside & jnp.asarray(scene.IS_RECEPTACLE)[None, :] & ~held[:, None]


def location(lay: Layout, data: mjx.Data, holding) -> jax.Array:
    """[N] int32 receptacle each object rests in; -1 none / held / floor."""
    inr = in_receptacle(lay, data, holding)
    return jnp.where(inr.any(-1), jnp.argmax(inr, -1), -1).astype(jnp.int32)


_SITE_LOCAL = np.array(  # in each fixture's frame; every fixture but the table has a handle
    [scene.HANDLE_SITE.get(f, (0.0, 0.0, scene.SUPPORT_TOP[scene.TABLE])) for f in range(6)],
    np.float32,
)


def handle_site(lay: Layout, data: mjx.Data) -> jax.Array:
    """[6, 3] world position of each fixture's interaction site (table: centre)."""
    base = jnp.concatenate([fixture_xy(lay, data), jnp.zeros((6, 1))], -1)
    return base + jnp.asarray(_SITE_LOCAL)


REACH = 0.30  # m, horizontal reach of the pick / place / open / toggle skills


def near_fixture(lay: Layout, data: mjx.Data) -> jax.Array:
    """[6] bool: gripper within reach of the fixture (horizontal distance to its base)."""
    g = gripper_pos(lay, data)
    return jnp.linalg.norm(fixture_xy(lay, data) - g[None, :2], axis=-1) < REACH


def near_object(lay: Layout, data: mjx.Data) -> jax.Array:
    """[N] bool: gripper within reach of the object."""
    g = gripper_pos(lay, data)
    return jnp.linalg.norm(object_pos(lay, data)[:, :2] - g[None, :2], axis=-1) < REACH
