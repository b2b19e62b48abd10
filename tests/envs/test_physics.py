"""MJX and MuJoCo's C engine agree on the household scene.

One scripted control trajectory (pick an object off the table with the weld,
swing the fridge lid open, carry the object over the fridge, release it, close
the lid) is stepped with ``mujoco.mj_step`` (float64) and with ``mjx.step``
(float32, one jitted scan) from the same initial state under the same controls
and weld switches, and the joint positions are compared at every step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from recapa_jax import envs
from recapa_jax.envs import scene, world

# Tolerance on max |qpos_C - qpos_MJX| over the trajectory, in metres (slide
# joints) and radians (hinges). MJX runs in float32 (eps 1.2e-7) against the C
# engine's float64, so the two drift apart slowly through the contact and weld
# constraint solves: about 1e-5 over these 420 steps on the CPU. 1e-3 leaves a
# 100x margin for other backends (GPU reductions in another order) and is still
# 30x below the smallest threshold the skills read qpos through (0.03 m: grasp
# reach, receptacle height band; 0.1 rad and more for lid / cover / switch
# states), while a real modelling difference (a missing contact, a weld that
# does not hold, a lid that does not swing) moves qpos by centimetres to radians.
QPOS_TOL = 1e-3
NUM_STEPS = 420


def _schedule(env):
    """Per-step controls [T, nu] and weld switches [T, neq] plus the initial qpos."""
    m = env.mj_model
    lay = env.layout
    table = scene.LAYOUT_SLOTS[scene.TABLE]
    fridge = scene.LAYOUT_SLOTS[scene.FRIDGE]
    obj0 = np.array(
        [table[0], table[1], scene.SUPPORT_TOP[scene.TABLE] + scene.OBJECT_RADIUS + 0.003]
    )
    drop = scene.GRIPPER_RADIUS + scene.OBJECT_RADIUS + 0.005
    g0 = np.array([0.0, 0.0, scene.SAFE_Z])
    # gripper way-points (time step, position); linear in between
    release_z = (
        scene.SUPPORT_TOP[scene.FRIDGE] + 2 * scene.OBJECT_RADIUS + scene.GRIPPER_RADIUS + 0.03
    )
    wps = [
        (0, g0),
        (60, np.array([obj0[0], obj0[1], scene.SAFE_Z])),
        (110, obj0 + [0, 0, drop]),  # on the object
        (130, obj0 + [0, 0, drop]),  # weld at 120
        (180, np.array([obj0[0], obj0[1], scene.SAFE_Z])),
        (260, np.array([fridge[0], fridge[1], scene.SAFE_Z])),  # lid opens from 150
        (310, np.array([fridge[0], fridge[1], release_z])),
        (330, np.array([fridge[0], fridge[1], release_z])),  # release at 320
        (370, np.array([fridge[0], fridge[1], scene.SAFE_Z])),  # lid closes from 375
        (NUM_STEPS, np.array([fridge[0], fridge[1], scene.SAFE_Z])),
    ]
    ts = np.array([t for t, _ in wps], float)
    pts = np.stack([p for _, p in wps])
    ctrl = np.zeros((NUM_STEPS, m.nu))
    for i in range(3):
        ctrl[:, i] = np.interp(np.arange(1, NUM_STEPS + 1), ts, pts[:, i])
    fc = lay.fixture_ctrl[scene.FRIDGE]
    ctrl[150:375, fc] = -scene.LID_OPEN_ANGLE
    eq = np.zeros((NUM_STEPS, m.neq), bool)
    eq[120:320, 0] = True
    qpos = np.zeros(m.nq)
    qpos[lay.gripper_qpos] = g0
    qpos[lay.obj_qpos[0]] = obj0 - lay.obj_park[0]
    return ctrl, eq, qpos


@pytest.fixture(scope="module")
def trajectories():
    env = envs.make("household")
    m = env.mj_model
    ctrl, eq, qpos0 = _schedule(env)

    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    d.ctrl[:] = ctrl[0]
    mujoco.mj_forward(m, d)
    dx0 = mjx.put_data(m, d)

    q_c = np.zeros((NUM_STEPS, m.nq))
    for t in range(NUM_STEPS):
        d.ctrl[:] = ctrl[t]
        d.eq_active[:] = eq[t]
        mujoco.mj_step(m, d)
        q_c[t] = d.qpos

    mx = env.mjx_model

    @jax.jit
    def run(dx, ctrl, eq):
        def body(dx, u):
            c, e = u
            dx = mjx.step(mx, dx.replace(ctrl=c, eq_active=e))
            return dx, dx.qpos

        return jax.lax.scan(body, dx, (ctrl, eq))[1]

    q_x = np.asarray(run(dx0, jnp.asarray(ctrl, jnp.float32), jnp.asarray(eq)))
    return env, q_c, q_x


def test_trajectory_does_what_it_says(trajectories):
    """Sanity of the scenario, in both engines: the object ends on the fridge floor, lid shut."""
    env, q_c, q_x = trajectories
    lay = env.layout
    fridge = scene.LAYOUT_SLOTS[scene.FRIDGE]
    for q in (q_c, q_x):
        obj = lay.obj_park[0] + q[-1, lay.obj_qpos[0]]
        assert np.linalg.norm(obj[:2] - fridge) < 0.05, obj
        assert abs(obj[2] - (scene.SUPPORT_TOP[scene.FRIDGE] + scene.OBJECT_RADIUS)) < 0.02, obj
        lid = q[:, lay.fixture_qpos[scene.FRIDGE]]
        assert lid.min() < -1.2  # it opened
        assert lid[-1] > -0.12  # and closed again
        # the weld carried the object: lifted well above the table while held
        z_held = lay.obj_park[0, 2] + q[200, lay.obj_qpos[0, 2]]
        assert z_held > scene.SAFE_Z - 0.2


def test_mjx_matches_c_engine(trajectories):
    _, q_c, q_x = trajectories
    assert np.isfinite(q_x).all()
    err = np.abs(q_c - q_x).max(axis=1)
    worst = int(err.argmax())
    assert err.max() < QPOS_TOL, f"max |qpos diff| {err.max():.2e} at step {worst} (tol {QPOS_TOL})"


def test_layout_resolves_model_indices():
    env = envs.make("household")
    m = env.mj_model
    lay = env.layout
    assert lay.obj_qpos.shape == (env.config.num_slots, 3)
    assert m.neq == env.config.num_slots  # one grasp weld per object slot
    assert world.Layout.from_model(m, env.config.num_slots).gripper_body == m.body("gripper").id
