"""The rollout split over 4 forced CPU devices gives the one-device logs, and its logs
really are split along the env axis (a subprocess: XLA_FLAGS must be set before JAX
starts).

"The same" is bitwise against the one-device runner run on each device's block of envs;
against one batch of all N envs it is bitwise for every discrete log, while a few
observation floats differ by ~1 ulp: XLA's CPU code depends on the batch size (N = 8 vs
2 differ the same way on a single device)."""

import os
import subprocess
import sys
import textwrap

from subprocess_env import forced_cpu_env

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# A tiny env (2 subgoals, 8 physics substeps) and a cheap stochastic policy with a carry
# and extras, so that keys, carries, injection and the extras dict all cross the split.
WORKER = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    from recapa_jax import envs, rollout
    from recapa_jax.train.sharding import make_mesh

    assert jax.device_count() == 4, jax.devices()
    env = envs.make("household", max_horizon=2, substeps=8)

    def init(key, state):
        return jnp.zeros((), jnp.int32)

    def act(carry, state, key):
        a = jax.random.randint(key, (), 0, env.num_actions)
        extras = {"u": jax.random.uniform(key, (3,)), "count": carry}
        return a, carry + 1, extras

    policy = (init, act)
    keys = jax.random.split(jax.random.PRNGKey(7), 8)
    inj = rollout.Perturbation(inject_prob=0.3)
    one = rollout.make_runner(env, policy, 6, inj)(keys)
    mesh = make_mesh()
    run4 = rollout.make_runner(env, policy, 6, inj, mesh=mesh)
    four = run4(keys)

    flat1, tree1 = jax.tree.flatten(one)
    flat4, tree4 = jax.tree.flatten(four)
    assert tree1 == tree4 and len(flat1) > 20
    assert one.extras["u"].shape == (8, 6, 3)
    assert one.injected.any()
    # Bitwise: each device runs the one-device program on its block of 2 envs.
    blocks = [rollout.make_runner(env, policy, 6, inj)(keys[i : i + 2]) for i in (0, 2, 4, 6)]
    blocks = jax.tree.map(lambda *b: np.concatenate(b), *blocks)
    for x, y, b in zip(flat1, flat4, jax.tree.leaves(blocks)):
        np.testing.assert_array_equal(np.asarray(y), b)
        # Against one batch of 8: XLA's CPU code for a batch of 8 rounds a few physics
        # floats differently than for a batch of 2 (also on one device), by ~1 ulp.
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-6)
        else:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert len(y.sharding.device_set) == 4, y.sharding
        shards = y.addressable_shards
        assert len(shards) == 4 and all(s.data.shape[0] == 2 for s in shards), y.sharding
        assert sorted(s.index[0].start for s in shards) == [0, 2, 4, 6]
    try:
        run4(keys[:6])
    except ValueError as e:
        assert "multiple of 4" in str(e), e
    else:
        raise AssertionError("6 envs over 4 devices should be refused")
    print("OK")
    """
)


def test_sharded_rollout_matches_one_device():
    env = forced_cpu_env(4)
    r = subprocess.run(
        [sys.executable, "-c", WORKER],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=900,
    )
    assert r.returncode == 0 and "OK" in r.stdout, (r.stdout[-2000:], r.stderr[-5000:])
