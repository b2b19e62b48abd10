"""Bad configurations fail loudly outside jit; bad actions inside jit are labelled no-ops."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax import envs
from recapa_jax.envs import EnvConfig, skills, tasks


@pytest.mark.parametrize(
    "call,needle",
    [
        (lambda: envs.make("kitchen"), "'kitchen'"),
        (lambda: envs.make_config(families=("pick_place", "cook")), "'cook'"),
        (lambda: envs.make_config(families=()), "families"),
        (lambda: envs.make_config(horizon=0), "got 0"),
        (lambda: envs.make_config(horizon=-2), "got -2"),
        (lambda: envs.make_config(horizon=2.5), "got 2.5"),
        (lambda: EnvConfig(min_horizon=0), "got 0"),
        (lambda: envs.make_config(min_horizon=5, max_horizon=3), "(3)"),
        (lambda: envs.make_config(num_objects=7), "got 7"),
        (lambda: envs.make_config(num_objects=1), "got 1"),
        (lambda: envs.make_config(num_objects=9, num_slots=9), "num_objects=9"),
        (lambda: envs.make_config(templates="test"), "'test'"),
        (lambda: envs.make_config(substeps=4), "got 4"),
        (lambda: envs.make_config(timestep=0.0), "got 0.0"),
        (lambda: envs.make_config(horizon=1, families=("clean", "heat")), "horizon 1"),
        (lambda: envs.make_config(num_object=3), "['num_object']"),
        (lambda: envs.make("household", horizon=0), "got 0"),
    ],
)
def test_bad_config_raises_naming_the_value(call, needle):
    with pytest.raises(ValueError) as e:
        call()
    assert needle in str(e.value), str(e.value)


def test_more_objects_than_the_scene_holds_names_the_capacity():
    with pytest.raises(ValueError, match=r"num_slots=6") as e:
        envs.make_config(num_objects=7)
    assert "7" in str(e.value)


def test_good_configs_are_accepted():
    for name in envs.REGISTRY:
        cfg = envs.make_config(name)
        assert cfg.max_steps == cfg.extra_steps + cfg.steps_per_subgoal * cfg.max_horizon
    cfg = envs.make_config("household", horizon=12, num_objects=6)
    assert (cfg.min_horizon, cfg.max_horizon) == (12, 12)
    assert envs.make_config(families=["clean"]).families == ("clean",)
    assert hash(cfg) == hash(envs.make_config("household", horizon=12, num_objects=6))


def test_wrong_size_continuous_action_raises_outside_jit(sweep_env):
    env = sweep_env
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=rf"size {env.action_size}.*\(5,\)"):
        jax.eval_shape(env.step, state, jnp.zeros(5))
    # the right size traces (verb scores then argument scores)
    assert env.action_size == skills.NUM_VERBS + 1 + skills.NUM_ARGS == 21
    out = jax.eval_shape(env.step, state, jnp.zeros(env.action_size))
    assert out.obs.shape == state.obs.shape


def test_continuous_encoding_decodes_by_argmax(sweep_env):
    env = sweep_env
    for verb, arg in [(skills.GOTO, 0), (skills.PICK, 7), (skills.TOGGLE, 13)]:
        v = np.full(env.action_size, -1.0)
        v[verb] = 1.0
        v[skills.NUM_VERBS + 1 + arg] = 1.0
        assert int(env.as_discrete(jnp.asarray(v))) == skills.encode(verb, arg)
    v = np.zeros(env.action_size)
    v[skills.NUM_VERBS] = 1.0  # the done score wins: arguments are ignored
    v[skills.NUM_VERBS + 1 + 3] = 5.0
    assert int(env.as_discrete(jnp.asarray(v))) == skills.DONE


@pytest.mark.parametrize("action", [-3, -1, skills.NUM_ACTIONS, 10_000])
def test_out_of_range_action_in_jit_is_a_labelled_noop(pool, step1, action):
    env = pool.env
    s0 = pool.take(7)
    s1 = step1(s0, action)
    info = {k: np.asarray(v) for k, v in s1.info.items()}
    assert info["invalid"] and info["error_action"] and not info["action_ok"]
    assert int(info["executed_action"]) == action
    assert np.isfinite(np.asarray(s1.obs)).all() and np.isfinite(float(s1.reward))
    ws0, ws1 = s0.pipeline_state, s1.pipeline_state
    assert int(ws1.t) == 1 and not bool(ws1.ended) and float(s1.done) == 0.0
    assert int(ws1.holding) == int(ws0.holding)
    assert np.isfinite(np.asarray(ws1.data.qpos)).all()
    # nothing moved beyond settling (5 mm servo sag, objects dropping their 3 mm
    # reset gap, the lid resting on its hinge stop at 0.012 rad)
    lay = env.layout
    q0, q1 = np.asarray(ws0.data.qpos), np.asarray(ws1.data.qpos)
    bodies = np.concatenate([lay.gripper_qpos, lay.obj_qpos.reshape(-1)])
    assert np.abs(q1[bodies] - q0[bodies]).max() < 0.01
    joints = lay.fixture_qpos[lay.fixture_qpos >= 0]
    assert np.abs(q1[joints] - q0[joints]).max() < 0.05
    # and the episode goes on normally: the oracle's action still works afterwards
    s2 = step1(s1, int(s1.info["oracle_action"]))
    assert bool(s2.info["action_ok"]) and not bool(s2.info["error_action"])


def test_valid_action_ids_cover_the_action_space():
    names = {skills.action_name(a) for a in range(skills.NUM_ACTIONS)}
    assert len(names) == skills.NUM_ACTIONS  # every id is a distinct action
    assert skills.action_name(skills.DONE) == "done"
    assert skills.action_name(-3).startswith("invalid")
    assert skills.NUM_ARGS == tasks.NUM_OBJECT_TYPES + 6
