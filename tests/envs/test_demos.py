"""Expert demonstrations are deterministic in their seed and survive a save/load round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from recapa_jax import envs
from recapa_jax.data import demos
from recapa_jax.episodes import Episodes

N = 8


@pytest.fixture(scope="module")
def demo_env():
    return envs.make("household", horizon=2)  # 28-step episodes: cheap to simulate


@pytest.fixture(scope="module")
def two_runs(demo_env):
    a = demos.generate_demos(demo_env, N, seed=5, chunk=N, progress=False)
    b = demos.generate_demos(demo_env, N, seed=5, chunk=N, progress=False)
    return a, b


def _fields(eps):
    return {f.name: np.asarray(getattr(eps, f.name)) for f in dataclasses.fields(Episodes)}


def test_same_seed_same_demos(two_runs):
    a, b = two_runs
    fa, fb = _fields(a), _fields(b)
    for name in fa:
        np.testing.assert_array_equal(fa[name], fb[name], err_msg=name)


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
