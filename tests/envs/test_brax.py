"""The environment under brax's training wrappers and brax's PPO trainer (via the shim)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from recapa_jax import envs
from recapa_jax.baselines import brax_compat, ppo
from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs import skills

B = 4
EPISODE_LENGTH = 5


def _continuous(action_id, size):
    """Discrete id -> the float vector PPO would emit for it (one-hot verb and argument)."""
    v = jnp.zeros(size)
    is_done = action_id == skills.DONE
    verb = jnp.where(is_done, skills.NUM_VERBS, action_id // skills.NUM_ARGS)
    v = v.at[verb].set(1.0)
    return jnp.where(is_done, v, v.at[skills.NUM_VERBS + 1 + action_id % skills.NUM_ARGS].set(1.0))


@pytest.fixture(scope="module")
def wrapped():
    """household_rl under VmapWrapper + EpisodeWrapper + AutoResetWrapper, jitted."""
    env = envs.make("household_rl")
    w = brax_training.wrap(env, episode_length=EPISODE_LENGTH)

    @jax.jit
    def step(state, override):
        """Oracle actions, except where ``override`` [B] >= 0; as continuous vectors."""
        a = jax.vmap(lambda ws: oracle_lib.oracle(env.layout, ws)[0])(state.pipeline_state)
        a = jnp.where(override >= 0, override, a)
        return w.step(state, jax.vmap(lambda i: _continuous(i, env.action_size))(a))

    return env, jax.jit(w.reset), step


def _rows_equal(tree_a, tree_b, i):
    la, lb = jax.tree.leaves(tree_a), jax.tree.leaves(tree_b)
    assert len(la) == len(lb)
    return all(
        np.array_equal(np.asarray(a)[i], np.asarray(b)[i]) for a, b in zip(la, lb, strict=True)
    )


def test_wrapped_batch_reset_and_step(wrapped):
    env, reset, step = wrapped
    s = reset(jax.random.split(jax.random.PRNGKey(0), B))
    assert s.obs.shape == (B, env.observation_size)
    assert s.pipeline_state.t.shape == (B,)
    s1 = step(s, -jnp.ones(B, jnp.int32))
    assert np.isfinite(np.asarray(s1.obs)).all()
    assert (np.asarray(s1.pipeline_state.t) == 1).all()
    assert (np.asarray(s1.info["steps"]) == 1).all()
    # oracle actions, decoded from their continuous encoding, are labelled correct
    assert not np.asarray(s1.info["error_action"]).any()
    assert np.asarray(s1.info["action_ok"]).all()


def test_auto_reset_restores_a_fresh_episode(wrapped):
    env, reset, step = wrapped
    s0 = reset(jax.random.split(jax.random.PRNGKey(1), B))
    first = s0.info["first_pipeline_state"]
    # env 0 says "done" at once: a premature end, auto-reset in the same step
    s1 = step(s0, jnp.array([skills.DONE, -1, -1, -1], jnp.int32))
    assert np.asarray(s1.done).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert bool(s1.info["error_subgoal"][0])  # the transition's labels are kept
    assert _rows_equal(s1.pipeline_state, first, 0)  # world, task and latches reset
    assert np.array_equal(np.asarray(s1.obs[0]), np.asarray(s0.obs[0]))
    ws = s1.pipeline_state
    assert int(ws.t[0]) == 0 and not bool(ws.ended[0]) and not np.asarray(ws.flags[0]).any()
    assert not _rows_equal(s1.pipeline_state, first, 1)  # the others went on
    # the episode limit truncates the rest and resets them too
    s = s1
    for _ in range(EPISODE_LENGTH - 1):
        s = step(s, -jnp.ones(B, jnp.int32))
    assert np.asarray(s.done)[1:].tolist() == [1.0] * (B - 1)
    assert np.asarray(s.info["truncation"])[1:].tolist() == [1.0] * (B - 1)
    for i in range(1, B):
        assert _rows_equal(s.pipeline_state, first, i)
    assert (np.asarray(s.pipeline_state.t) == 0)[1:].all()
    # and stepping on from the reset state starts the same tasks over
    s2 = step(s, -jnp.ones(B, jnp.int32))
    assert (np.asarray(s2.pipeline_state.t)[1:] == 1).all()
    np.testing.assert_array_equal(
        np.asarray(s2.pipeline_state.task.prompt_tokens), np.asarray(first.task.prompt_tokens)
    )


# -------------------------------------------------------------------- shim --
def test_shim_replicates_a_pytree_over_devices():
    devices = jax.local_devices()
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "n": jnp.int32(7), "k": jax.random.key(3)}
    out = brax_compat.device_put_replicated(tree, devices)
    assert jax.tree.structure(out) == jax.tree.structure(tree)
    D = len(devices)
    assert out["w"].shape == (D, 2, 3) and out["n"].shape == (D,) and out["k"].shape == (D,)
    np.testing.assert_array_equal(
        np.asarray(out["w"]), np.broadcast_to(np.asarray(tree["w"]), (D, 2, 3))
    )
    for leaf in (out["w"], out["n"]):
        assert isinstance(leaf.sharding, jax.sharding.NamedSharding)
        assert leaf.sharding.spec == jax.sharding.PartitionSpec(leaf.sharding.mesh.axis_names[0])
        assert [s.device for s in leaf.addressable_shards] == devices
        assert all(s.data.shape == (1, *leaf.shape[1:]) for s in leaf.addressable_shards)
    with pytest.raises(ValueError, match="non-empty"):
        brax_compat.device_put_replicated(tree, [])


def test_shim_install_is_idempotent_and_scoped():
    had_it = brax_compat.installed()
    if had_it:
        pytest.skip("this JAX still provides device_put_replicated")
    with brax_compat.replicated_device_put():
        assert brax_compat.installed()
        assert jax.device_put_replicated is brax_compat.device_put_replicated
        assert brax_compat.install() is False  # second install: nothing to do
        with brax_compat.replicated_device_put():  # nested: still installed after
            pass
        assert brax_compat.installed()
    assert not brax_compat.installed()
    assert brax_compat.install() is True
    assert brax_compat.install() is False
    brax_compat.uninstall()
    assert not brax_compat.installed()


def test_shim_over_two_devices_feeds_pmap():
    """Two host devices (a subprocess): one slice per device, consumed by jax.pmap."""
    code = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        from recapa_jax.baselines import brax_compat
        devs = jax.local_devices()
        assert len(devs) == 2, devs
        x = brax_compat.device_put_replicated({"a": jnp.arange(3.0)}, devs)["a"]
        assert x.shape == (2, 3)
        assert [s.device for s in x.addressable_shards] == devs
        y = jax.pmap(lambda v: v * 2 + jax.lax.axis_index("i"), axis_name="i")(x)
        np.testing.assert_array_equal(np.asarray(y), [[0, 2, 4], [1, 3, 5]])
        print("OK")
        """
    )
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]


# --------------------------------------------------------------------- PPO --
PPO_TINY = dict(
    num_envs=8,
    batch_size=8,
    num_minibatches=2,
    unroll_length=5,
    num_updates_per_batch=1,
    episode_length=20,
    num_evals=2,
    num_eval_envs=4,
)
PPO_STEPS = 160  # two training steps of 8 x 5 x 2 env steps


@pytest.fixture(scope="module")
def trained():
    progress = []
    make_policy, params, metrics = ppo.train_ppo(
        None, PPO_STEPS, seed=0, progress_fn=lambda step, m: progress.append(step), **PPO_TINY
    )
    return make_policy, params, metrics, progress


@pytest.mark.slow
def test_brax_ppo_trains_through_the_shim(trained):
    make_policy, params, metrics, progress = trained
    assert not brax_compat.installed() or not brax_compat._installed_by_us  # scoped
    assert progress == [0, PPO_STEPS]  # a couple of evaluations: at 0 and at the end
    assert len(params) == 3  # normaliser, policy, value
    for k in ("eval/episode_reward", "eval/episode_success", "training/policy_loss"):
        assert k in metrics, sorted(metrics)
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    leaves = jax.tree.leaves(params)
    assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
    env = envs.make("household_rl")
    obs = jnp.zeros((3, env.observation_size))
    act, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(0))
    assert act.shape == (3, env.action_size) and np.isfinite(np.asarray(act)).all()


@pytest.mark.slow
def test_evaluate_ppo_with_the_rollout_runner(trained):
    make_policy, params, _, _ = trained
    logs = ppo.evaluate_ppo(
        "household_rl", make_policy, params, num_episodes=4, seed=1, num_steps=8
    )
    assert logs.executed.shape == (4, 8) and logs.success.shape == (4,)
    assert ((logs.executed >= 0) & (logs.executed < skills.NUM_ACTIONS)).all()
    assert logs.extras["ppo_action"].shape == (4, 8, envs.make("household_rl").action_size)
    assert np.isfinite(logs.obs).all()


def test_train_ppo_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_timesteps"):
        ppo.train_ppo(None, 0)
    with pytest.raises(ValueError, match=r"multiple of num_envs \(3\)"):
        ppo.train_ppo(None, 10, num_envs=3, batch_size=4, num_minibatches=2)
    with pytest.raises(TypeError, match="EnvConfig"):
        ppo.resolve_env(42)
    assert ppo.resolve_env(None).config.shaped_reward and ppo.resolve_env(None).config.task_in_obs
