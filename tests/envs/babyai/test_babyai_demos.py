"""Bot demonstrations: the Episodes contract, the disk cache (hit, miss on a changed
key, a foreign key never hits), determinism across worker counts, seed blocks."""

from __future__ import annotations

import os

import numpy as np
import pytest

from recapa_jax.envs.babyai import demos as demos_lib
from recapa_jax.envs.babyai import vocab
from recapa_jax.envs.babyai.demos import episode_seeds, generate_demos
from recapa_jax.envs.babyai.episode import EpisodeRunner
from recapa_jax.episodes import Episodes

LEVEL = "BabyAI-SynthSeq-v0"
SEEDS = [1, 2, 6, 10]  # short episodes, 1 to 2 clauses


def arrays(d):
    ep = d.episodes
    out = {k: np.asarray(getattr(ep, k)) for k in ep.__dataclass_fields__}
    out.update(seeds=d.seeds, deps=d.deps, bot_failed=d.bot_failed, missions=d.missions)
    return out


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape and (a[k] == b[k]).all(), k


@pytest.fixture(scope="module")
def small():
    return generate_demos(LEVEL, 4, seeds=SEEDS, num_workers=0, cache_dir=None, progress=False)


def test_episodes_contract(small):
    ep = small.episodes
    assert isinstance(ep, Episodes)
    e, t = ep.actions.shape
    assert e == 4 and t == int(ep.lengths.max())
    assert ep.obs.shape == (e, t, 150) and ep.obs.dtype == np.float32
    for name, dtype in [("actions", np.int32), ("lengths", np.int32), ("subgoal_index", np.int32)]:
        assert getattr(ep, name).dtype == dtype, name
    assert ep.subgoal_tokens.shape == (e, vocab.MAX_SUBGOALS, vocab.MAX_SUBGOAL_LEN)
    assert ep.prompt_tokens.shape == (e, vocab.MAX_PROMPT_LEN)
    assert ep.family.shape == (e, vocab.MAX_SUBGOALS)
    assert (ep.valid == (np.arange(t)[None] < ep.lengths[:, None])).all()
    assert ep.success.all() and not small.bot_failed.any()
    assert not ep.error_action.any() and not ep.error_subgoal.any()
    assert (ep.horizon == ep.num_subgoals).all()
    assert small.seeds.tolist() == SEEDS and small.deps.shape == (e, 4, 4)
    for i in range(e):
        n, s = int(ep.lengths[i]), int(ep.num_subgoals[i])
        assert vocab.detokenize(ep.prompt_tokens[i]) == small.missions[i]
        assert ((ep.family[i, :s] >= 0) & (ep.family[i, :s] < 4)).all()
        assert (ep.family[i, s:] == -1).all() and (ep.subgoal_tokens[i, s:] == 0).all()
        idx = ep.subgoal_index[i, :n]
        assert (np.diff(idx) >= 0).all() and idx.max() < s
        assert ((ep.actions[i, :n] >= 0) & (ep.actions[i, :n] < 6)).all()
    assert (ep.num_subgoals == 2).any()
    # the demonstration replays: the same seed and actions give the same observations
    runner = EpisodeRunner(LEVEL, ties=False)
    runner.reset(SEEDS[0])
    for k in range(int(ep.lengths[0])):
        assert (runner.obs == ep.obs[0, k]).all()
        assert runner.true_subgoal() == ep.subgoal_index[0, k]
        runner.step(int(ep.actions[0, k]))
    assert runner.success


def test_episodes_pass_the_model_pipeline_check(small):
    import dataclasses

    from recapa_jax.data.windows import validate_episodes
    from recapa_jax.models.config import ModelConfig

    cfg = dataclasses.replace(
        ModelConfig(),
        obs_dim=150,
        num_actions=7,
        vocab_size=vocab.VOCAB_SIZE,
        max_text_len=vocab.MAX_PROMPT_LEN,
    )
    validate_episodes(small.episodes, cfg)


def test_cache_and_determinism_across_workers(tmp_path, small):
    cache = str(tmp_path / "cache")
    kwargs = dict(seeds=SEEDS, cache_dir=cache, progress=False)
    first = generate_demos(LEVEL, 4, num_workers=2, chunk_size=1, **kwargs)
    assert not first.from_cache and first.seconds > 0
    files = os.listdir(cache)
    assert len(files) == 1 and files[0].startswith(LEVEL) and files[0].endswith(".npz")
    assert_same(arrays(first), arrays(small))  # 2 workers, chunks of 1 == in process
    hit = generate_demos(LEVEL, 4, num_workers=0, **kwargs)
    assert hit.from_cache and hit.key == first.key
    assert_same(arrays(hit), arrays(first))
    # any change of the key misses (and writes a second file)
    capped = generate_demos(LEVEL, 4, num_workers=0, max_steps=30, **kwargs)
    assert not capped.from_cache and capped.episodes.actions.shape[1] == 30
    assert capped.key["max_steps"] == 30 and len(os.listdir(cache)) == 2
    long_ep = np.asarray(small.episodes.lengths) > 30
    assert long_ep.any() and not np.asarray(capped.episodes.success)[long_ep].any()
    other = generate_demos(LEVEL, 2, seed=1, num_workers=0, cache_dir=cache, progress=False)
    assert not other.from_cache and other.seeds.tolist() == episode_seeds(2, 1).tolist()
    assert len(os.listdir(cache)) == 3
    assert not [f for f in os.listdir(cache) if f.startswith(".")]  # no temp file left


def test_a_foreign_key_never_hits(tmp_path):
    cache = str(tmp_path)
    kw = dict(seeds=SEEDS[:2], num_workers=0, cache_dir=cache, progress=False)
    d = generate_demos(LEVEL, 2, **kw)
    path = demos_lib.cache_path(cache, d.key, "seeds")
    assert os.path.exists(path)
    # same file name, different stored key (say a stale file of another minigrid)
    with np.load(path) as f:
        content = {k: f[k] for k in f.files if k != "__key__"}
    stale = dict(d.key, minigrid="0.0.0")
    demos_lib.save_cached(path, content, stale)
    again = generate_demos(LEVEL, 2, **kw)
    assert not again.from_cache
    assert generate_demos(LEVEL, 2, **kw).from_cache  # rewritten with the right key
    with open(path, "wb") as f:  # a truncated file is a miss, not a crash
        f.write(b"PK\x03\x04")
    assert not generate_demos(LEVEL, 2, **kw).from_cache


def test_cache_key_holds_the_configuration():
    key = demos_lib.cache_key(LEVEL, np.arange(3), None, 72, 17, 4)
    for field in ("level_id", "seeds_sha256", "max_steps", "minigrid", "gymnasium", "format"):
        assert field in key
    assert key != demos_lib.cache_key(LEVEL, np.arange(1, 4), None, 72, 17, 4)


def test_seed_blocks_are_disjoint():
    a, b = episode_seeds(1000, 0), episode_seeds(64, 1)
    demos_lib.check_disjoint(a, b)
    with pytest.raises(ValueError, match="overlap in 2 seeds"):
        demos_lib.check_disjoint([1, 2, 3], [2, 3, 4])
    with pytest.raises(ValueError, match="count"):
        episode_seeds(0)
    with pytest.raises(ValueError, match="distinct"):
        generate_demos(LEVEL, 2, seeds=[3, 3], cache_dir=None)
    with pytest.raises(ValueError, match="unknown BabyAI level id"):
        generate_demos("BabyAI-SynthSeq-v1", 2, cache_dir=None)


def test_bot_failures_are_kept_and_flagged():
    d = generate_demos("BabyAI-KeyInBox-v0", 2, num_workers=0, cache_dir=None, progress=False)
    assert d.bot_failed.all() and not np.asarray(d.episodes.success).any()
    assert d.seeds.tolist() == [0, 1]
