"""Expert demonstrations are deterministic in their seed, equal the rollout runner's oracle
episodes, survive a save/load round trip and are cached by their configuration."""

from __future__ import annotations

import dataclasses
import hashlib

import jax
import numpy as np
import pytest

from recapa_jax import envs, rollout
from recapa_jax.data import demos
from recapa_jax.envs.babyai import demos as babyai_demos
from recapa_jax.episodes import Episodes

N = 8
CHUNK = 4  # fewer slots than episodes: slots take new episodes as theirs end


@pytest.fixture(scope="module")
def demo_env():
    return envs.make("household", horizon=2)  # 28-step episodes: cheap to simulate


@pytest.fixture(scope="module")
def two_runs(demo_env):
    a = demos.generate_demos(demo_env, N, seed=5, chunk=CHUNK, progress=False)
    b = demos.generate_demos(demo_env, N, seed=5, chunk=CHUNK, progress=False)
    return a, b


def _fields(eps):
    return {f.name: np.asarray(getattr(eps, f.name)) for f in dataclasses.fields(Episodes)}


def test_same_seed_same_demos(two_runs):
    a, b = two_runs
    fa, fb = _fields(a), _fields(b)
    for name in fa:
        np.testing.assert_array_equal(fa[name], fb[name], err_msg=name)


def _assert_same(a, b):
    fa, fb = _fields(a), _fields(b)
    for name in fa:
        assert fa[name].dtype == fb[name].dtype, name
        np.testing.assert_array_equal(fa[name], fb[name], err_msg=name)


def test_demos_equal_the_runners_oracle_episodes(two_runs, demo_env):
    """The pool simulates only the episodes' own steps; its episodes are the scan runner's
    (every step of T, frozen after the end), bit for bit at the same batch size."""
    runner = rollout.make_runner(demo_env, rollout.oracle_policy(demo_env), demo_env.max_steps)
    keys = np.asarray(demos.reset_keys(5, np.arange(N)))
    parts = [runner(keys[i : i + CHUNK]) for i in range(0, N, CHUNK)]
    logs = jax.tree.map(lambda *x: np.concatenate([np.asarray(v) for v in x]), *parts)
    _assert_same(demos.logs_to_episodes(logs), two_runs[0])


def test_cache_hit_equals_fresh_generation(two_runs, demo_env, tmp_path, capsys):
    gen = lambda: demos.generate_demos(demo_env, N, seed=5, chunk=CHUNK, cache_dir=str(tmp_path))
    _assert_same(gen(), two_runs[0])  # miss: generated and written
    (path,) = tmp_path.glob("*.npz")
    capsys.readouterr()
    _assert_same(gen(), two_runs[0])  # hit
    assert f"loaded from the cache {path}" in capsys.readouterr().out
    # another seed is another entry
    other = demos.generate_demos(
        demo_env, N, seed=6, chunk=CHUNK, progress=False, cache_dir=str(tmp_path)
    )
    assert len(list(tmp_path.glob("*.npz"))) == 2
    assert not np.array_equal(other.prompt_tokens, two_runs[0].prompt_tokens)


def test_cache_key_covers_every_field(demo_env):
    """Any environment field, E, the seed or the pool size gives another key and file."""
    cfg = demo_env.config
    base = demos.cache_key(cfg, N, 5, CHUNK)
    changed = [
        demos.cache_key(cfg, N + 1, 5, CHUNK),
        demos.cache_key(cfg, N, 6, CHUNK),
        demos.cache_key(cfg, N, 5, CHUNK + 1),
    ]
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if isinstance(v, bool):
            alts = [not v]
        elif isinstance(v, str):
            alts = ["eval" if v != "eval" else "all"]
        elif isinstance(v, tuple):
            alts = [v[:-1]]
        else:
            alts = [v + 1, v - 1]  # the first valid one
        for new in alts:
            try:
                other = dataclasses.replace(cfg, **{f.name: new})
            except ValueError:
                continue
            changed.append(demos.cache_key(other, N, 5, CHUNK))
            break
        else:
            raise AssertionError(f"no valid change of {f.name}")
    paths = {babyai_demos.cache_path("/c", k, "s") for k in [base, *changed]}
    assert len(paths) == len(changed) + 1
    assert {"jax", "jaxlib", "mujoco", "mujoco-mjx", "code_sha256"} <= set(base)


def test_corrupt_cache_entry_is_regenerated(two_runs, demo_env, tmp_path, capsys):
    gen = lambda: demos.generate_demos(
        demo_env, N, seed=5, chunk=CHUNK, progress=False, cache_dir=str(tmp_path)
    )
    gen()
    (path,) = tmp_path.glob("*.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a half-written entry
    capsys.readouterr()
    _assert_same(gen(), two_runs[0])
    assert f"cache entry {path} does not load; regenerating it" in capsys.readouterr().out
    key = demos.cache_key(demo_env.config, N, 5, CHUNK)
    assert babyai_demos.load_cached(str(path), key) is not None  # rewritten whole
    assert not list(tmp_path.glob(".*"))  # no temp file left


def test_episodes_differ_within_a_dataset(two_runs):
    """Each episode has its own key (fold_in(seed, i)): no two tasks or starts alike."""
    a, _ = two_runs
    assert len({a.prompt_tokens[i].tobytes() for i in range(N)}) > N // 2
    assert len({a.obs[i, 0].tobytes() for i in range(N)}) == N


def test_demos_are_expert_episodes(two_runs, demo_env):
    a, _ = two_runs
    T = demo_env.max_steps
    assert a.actions.shape == (N, T) and a.obs.shape[:2] == (N, T)
    assert a.success.all() and (a.horizon == 2).all()
    assert (a.lengths == a.valid.sum(-1)).all() and (a.lengths < T).all()
    assert not a.error_action[a.valid].any()
    assert np.isfinite(a.obs).all()


# The 8 demonstrations above as generated at commit 16870f8: the discrete fields exactly
# (a change to the task sampler, the skills, the oracle or the labels shows here), the
# observations' sum to float32 precision.
GOLDEN_SHA256 = "79e03f0af1445d4fffb452938d8009c2c44722a4c3ba47aac19bc4eb491f5b94"
GOLDEN_OBS_SUM = 4133.898911295768
DISCRETE = "actions valid lengths subgoal_index num_subgoals subgoal_tokens prompt_tokens".split()
DISCRETE += "family horizon error_action error_subgoal success".split()


def test_demos_equal_the_golden_values(two_runs):
    a, _ = two_runs
    digest = hashlib.sha256()
    for name in DISCRETE:
        digest.update(np.ascontiguousarray(getattr(a, name)).tobytes())
    assert digest.hexdigest() == GOLDEN_SHA256
    assert a.lengths.tolist() == [9, 7, 12, 10, 10, 13, 13, 11]
    np.testing.assert_allclose(np.asarray(a.obs, np.float64).sum(), GOLDEN_OBS_SUM, rtol=1e-5)


def test_save_load_round_trip(two_runs, demo_env, tmp_path):
    a, _ = two_runs
    path = tmp_path / "sub" / "demos.npz"
    demos.save_demos(str(path), a, demo_env.config, seed=5, note="test")
    b, meta = demos.load_demos(str(path))
    fa, fb = _fields(a), _fields(b)
    for name in fa:
        assert fa[name].dtype == fb[name].dtype, name
        np.testing.assert_array_equal(fa[name], fb[name], err_msg=name)
    assert meta["seed"] == 5 and meta["note"] == "test"
    cfg = dict(meta["env_config"])
    cfg["families"] = tuple(cfg["families"])
    assert envs.EnvConfig(**cfg) == demo_env.config


def test_load_rejects_foreign_files(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a recapa-jax demonstrations file"):
        demos.load_demos(str(path))


def _episodes(e: int, t: int, length: int, subgoal: int, labels=None) -> Episodes:
    steps = np.arange(t) < length
    return Episodes(
        obs=np.ones((e, t, 3), np.float32) * steps[None, :, None],
        actions=np.full((e, t), 2, np.int32) * steps,
        valid=np.broadcast_to(steps, (e, t)).copy(),
        lengths=np.full(e, length, np.int32),
        subgoal_index=np.full((e, t), subgoal, np.int32),
        num_subgoals=np.ones(e, np.int32),
        subgoal_tokens=np.zeros((e, 2, 4), np.int32),
        prompt_tokens=np.zeros((e, 5), np.int32),
        family=np.zeros((e, 2), np.int32),
        horizon=np.ones(e, np.int32),
        error_action=np.zeros((e, t), bool),
        error_subgoal=np.zeros((e, t), bool),
        success=np.ones(e, bool),
        labels=labels,
    )


def test_concatenate_pads_to_the_longest_and_keeps_labels():
    """Two sets of different lengths: the shorter padded (valid False, obs and actions 0,
    the subgoal index repeated), labels kept, the unlabelled part's actions standing in."""
    from recapa_jax.episodes import concatenate

    short = _episodes(2, 3, 2, subgoal=1)
    long = _episodes(1, 5, 5, subgoal=0, labels=np.full((1, 5), 4, np.int32))
    both = concatenate(short, long)
    assert both.obs.shape == (3, 5, 3) and both.num_episodes == 3
    np.testing.assert_array_equal(both.valid.sum(1), [2, 2, 5])
    np.testing.assert_array_equal(both.subgoal_index[0], [1, 1, 1, 1, 1])
    assert not both.obs[:2, 2:].any() and not both.actions[:2, 2:].any()
    np.testing.assert_array_equal(both.labels[0], [2, 2, 0, 0, 0])
    np.testing.assert_array_equal(both.labels[2], [4] * 5)
    assert concatenate(short).labels is None
