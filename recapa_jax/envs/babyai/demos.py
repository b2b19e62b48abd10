"""Bot demonstrations for any BabyAI level: parallel, seeded, cached on disk.

``generate_demos(level_id, count, seed)`` runs ``minigrid``'s ``BabyAIBot`` on
``count`` episodes whose level seeds are :func:`episode_seeds` ``(count, seed)``, in
``num_workers`` spawned worker processes (chunks handed out as workers free up, a
tqdm bar with rate and ETA), and returns :class:`BabyAIDemos`: an
:class:`~recapa_jax.episodes.Episodes` of NumPy arrays plus the per-episode
seeds, dependency matrices and bookkeeping. Every episode depends only on its own
seed, so the data are identical for any number of workers and chunk size.

Episodes fields (E episodes, T steps, O = 150, S = ``max_subgoals``):
``obs`` [E, T, O] float32 (before each step's action; layout in ``obs.py``),
``actions`` [E, T] int32 (the bot's), ``valid`` [E, T], ``lengths`` [E],
``subgoal_index`` [E, T] (the true current subgoal of each step from the planner's
verifier predicates: the step that completes clause k is labelled k),
``num_subgoals`` = ``horizon`` [E], ``subgoal_tokens`` [E, S, Ls],
``prompt_tokens`` [E, Lp], ``family`` [E, S] (clause kind: goto 0, pickup 1, open 2,
putnext 3; -1 padding), ``error_action`` = ``error_subgoal`` = False, ``success``
[E] (the level's own success signal). Padding: obs 0, actions 0, subgoal_index the
last valid value.

T is ``max_steps`` when given (also the step limit: an episode still running then
is cut, ``success`` False), else the longest generated episode (each episode then
runs under its level's own limit, recorded in ``level_max_steps``; padding every
episode to that limit, up to 3,456 steps on BossLevel, would be almost all padding).
An episode whose bot fails (a few bonus levels, e.g. KeyInBox, defeat it) stops where
it failed with ``success`` False and ``bot_failed`` True; it is kept, so the seed
list stays the one asked for: filter on ``success`` for clean demonstrations.

Cache: one ``.npz`` per configuration under ``cache_dir``, named by the level, the
count, the seed and a SHA-256 of the full key (level, seeds, step cap, padded
sizes, the pinned ``minigrid`` and ``gymnasium`` versions, the format version of
this module); the key is stored in the file and compared on load, so a hit is the
exact configuration or regenerated. Writes are atomic (``recapa_jax.files``): a
reader never sees a partial file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Sequence

import gymnasium
import minigrid
import numpy as np
from tqdm.auto import tqdm

from recapa_jax import files
from recapa_jax.envs.babyai import _procs, levels, vocab
from recapa_jax.envs.babyai.episode import EpisodeRunner, check_int

FORMAT_VERSION = 1
SEED_STRIDE = 10_000_000
DEFAULT_CACHE_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))),
    ".cache",
    "babyai_demos",
)


def episode_seeds(count: int, seed: int = 0) -> np.ndarray:
    """[count] int64 level seeds ``seed * SEED_STRIDE + arange(count)``: different
    ``seed`` values give disjoint blocks (for count <= SEED_STRIDE), so training,
    calibration and evaluation episodes never share a level."""
    check_int("count", count, 1)
    if count > SEED_STRIDE:
        raise ValueError(f"count={count} exceeds the seed block size {SEED_STRIDE}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    return int(seed) * SEED_STRIDE + np.arange(count, dtype=np.int64)


def check_disjoint(a, b, what: str = "seed lists") -> None:
    """Raise ``ValueError`` if two seed lists share a seed (naming a few)."""
    common = np.intersect1d(np.asarray(a), np.asarray(b))
    if common.size:
        raise ValueError(f"{what} overlap in {common.size} seeds, e.g. {common[:5].tolist()}")


@dataclasses.dataclass(frozen=True)
class BabyAIDemos:
    """Demonstrations and their bookkeeping.

    ``episodes``: :class:`~recapa_jax.episodes.Episodes` (NumPy leaves, see the
    module docstring); ``seeds`` [E] int64 level seeds; ``deps`` [E, S, S] bool
    (``deps[e, j, i]``: clause j needs clause i first); ``bot_failed`` [E] bool;
    ``level_max_steps`` [E] int32 (the level's own limit for the episode);
    ``missions`` [E] str; ``key`` the cache key; ``from_cache``; ``seconds`` spent
    generating (0 for a cache hit).
    """

    episodes: object
    seeds: np.ndarray
    deps: np.ndarray
    bot_failed: np.ndarray
    level_max_steps: np.ndarray
    missions: np.ndarray
    key: dict
    from_cache: bool = False
    seconds: float = 0.0


def run_demo(runner: EpisodeRunner, seed: int) -> dict:
    """One bot episode on ``runner`` (built with ``ties=False``) -> a record of arrays."""
    runner.reset(seed)
    obs, actions, subgoal = [], [], []
    while not runner.ended and runner.oracle.available:
        a = runner.oracle.action
        obs.append(runner.obs)
        actions.append(a)
        subgoal.append(runner.true_subgoal())
        runner.step(a)
    o = np.zeros((0, runner.obs_dim), np.float32) if not obs else np.stack(obs)
    if o.size and (o.min() < 0 or o.max() > 255):
        raise ValueError(f"observation values outside [0, 255] at seed {seed}")
    return {
        "seed": int(seed),
        "obs": o.astype(np.uint8),
        "actions": np.asarray(actions, np.int8),
        "subgoal": np.asarray(subgoal, np.int8),
        "success": bool(runner.success),
        "bot_failed": not runner.oracle.available or runner.oracle.rebuilds > 0,
        "prompt_tokens": runner.prompt_tokens,
        "subgoal_tokens": runner.subgoal_tokens,
        "family": runner.family,
        "deps": runner.deps,
        "num_subgoals": runner.plan.num_subgoals,
        "level_max_steps": runner.level_max_steps,
        "mission": runner.env.mission,
    }


def cache_key(
    level_id: str,
    seeds: np.ndarray,
    max_steps: int | None,
    prompt_len: int,
    subgoal_len: int,
    max_subgoals: int,
) -> dict:
    """Everything that determines a demonstration set (JSON-able)."""
    seeds = np.asarray(seeds, np.int64)
    return {
        "format": FORMAT_VERSION,
        "level_id": level_id,
        "count": int(seeds.size),
        "first_seed": int(seeds[0]),
        "seeds_sha256": hashlib.sha256(seeds.tobytes()).hexdigest(),
        "max_steps": None if max_steps is None else int(max_steps),
        "prompt_len": int(prompt_len),
        "subgoal_len": int(subgoal_len),
        "max_subgoals": int(max_subgoals),
        "minigrid": minigrid.__version__,
        "gymnasium": gymnasium.__version__,
    }


def cache_path(cache_dir: str, key: dict, seed_label: str) -> str:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    name = f"{key['level_id']}__n{key['count']}__{seed_label}__{digest}.npz"
    return os.path.join(cache_dir, name)


def _assemble(records: list[dict], max_steps: int | None) -> dict:
    """Per-episode records -> the padded arrays stored in the cache."""
    e = len(records)
    lengths = np.array([len(r["actions"]) for r in records], np.int32)
    t = int(max_steps) if max_steps is not None else max(1, int(lengths.max()))
    obs = np.zeros((e, t, records[0]["obs"].shape[-1]), np.uint8)
    actions, subgoal = np.zeros((e, t), np.int32), np.zeros((e, t), np.int32)
    for i, (r, n) in enumerate(zip(records, lengths, strict=True)):
        obs[i, :n], actions[i, :n], subgoal[i, :n] = r["obs"], r["actions"], r["subgoal"]
        subgoal[i, n:] = r["subgoal"][-1] if n else 0

    def field(name, dtype):  # one per-episode value of every record, stacked
        return np.stack([r[name] for r in records]).astype(dtype)

    num_subgoals = field("num_subgoals", np.int32)
    return {
        "obs": obs,
        "actions": actions,
        "valid": np.arange(t)[None, :] < lengths[:, None],
        "lengths": lengths,
        "subgoal_index": subgoal,
        "num_subgoals": num_subgoals,
        "subgoal_tokens": field("subgoal_tokens", np.int32),
        "prompt_tokens": field("prompt_tokens", np.int32),
        "family": field("family", np.int32),
        "horizon": num_subgoals.copy(),
        "error_action": np.zeros((e, t), bool),
        "error_subgoal": np.zeros((e, t), bool),
        "success": field("success", bool),
        "seeds": field("seed", np.int64),
        "deps": field("deps", bool),
        "bot_failed": field("bot_failed", bool),
        "level_max_steps": field("level_max_steps", np.int32),
        "missions": np.array([r["mission"] for r in records]),
    }


def _from_arrays(arrays: dict, key: dict, from_cache: bool, seconds: float) -> BabyAIDemos:
    from recapa_jax.episodes import Episodes  # imports JAX / Flax: the parent only

    # optional Episodes fields (``labels``: on-policy targets) are absent from bot data
    fields = {f.name: arrays[f.name] for f in dataclasses.fields(Episodes) if f.name in arrays}
    episodes = Episodes(**{**fields, "obs": fields["obs"].astype(np.float32)})
    book = (arrays[k] for k in ("seeds", "deps", "bot_failed", "level_max_steps", "missions"))
    return BabyAIDemos(episodes, *book, key=key, from_cache=from_cache, seconds=seconds)


def load_cached(path: str, key: dict) -> dict | None:
    """The arrays of a cache file whose stored key equals ``key``, else None (missing,
    partial, corrupt or another configuration's file: the caller regenerates)."""
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
            stored = json.loads(str(f["__key__"]))
            if stored != key:
                return None
            return {k: f[k] for k in f.files if k != "__key__"}
    except Exception:  # noqa: BLE001 - missing, BadZipFile, KeyError, ValueError, EOFError...
        return None


def save_cached(path: str, arrays: dict, key: dict) -> None:
    with files.atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, __key__=np.array(json.dumps(key, sort_keys=True)), **arrays)


def _generate(level_id, seeds, runner_kwargs, num_workers, chunk_size, progress) -> list[dict]:
    bar = dict(desc=f"{level_id} demos", unit="ep", disable=not progress)
    if num_workers == 0:
        runner = EpisodeRunner(level_id, **runner_kwargs)
        return [run_demo(runner, int(s)) for s in tqdm(seeds, **bar)]
    chunks = [seeds[i : i + chunk_size] for i in range(0, len(seeds), chunk_size)]
    payloads = [
        {"level_id": level_id, "seeds": [int(s) for s in c], "runner": runner_kwargs}
        for c in chunks
    ]
    with tqdm(total=len(seeds), **bar) as b:
        results = _procs.run_pool("demos", payloads, num_workers, b.update, list(map(len, chunks)))
    return [r for chunk in results for r in chunk]


def _seed_list(count: int, seed: int, seeds) -> tuple[np.ndarray, str]:
    """The level seeds [E] (``seeds`` checked, else :func:`episode_seeds`) and their label
    in the cache file's name."""
    if seeds is None:
        return episode_seeds(count, seed), f"seed{int(seed)}"
    arr = np.asarray(seeds, np.int64).reshape(-1)
    if arr.size != count:
        raise ValueError(f"{arr.size} seeds given for count={count}")
    if np.unique(arr).size != arr.size or (arr < 0).any():
        raise ValueError("seeds must be distinct non-negative ints")
    return arr, "seeds"


def _pool_sizes(count: int, num_workers: int | None, chunk_size: int | None) -> tuple[int, int]:
    """Checked worker count (None: the CPUs) and episodes per work item (None: about 4
    items per worker, at most 32)."""
    if num_workers is None:
        num_workers = os.cpu_count() or 1
    check_int("num_workers", num_workers, 0)
    if chunk_size is None:
        chunk_size = max(1, min(32, math.ceil(count / (4 * max(1, num_workers)))))
    check_int("chunk_size", chunk_size, 1)
    return int(num_workers), int(chunk_size)


def generate_demos(
    level_id: str,
    count: int,
    seed: int = 0,
    *,
    seeds: Sequence[int] | None = None,
    max_steps: int | None = None,
    num_workers: int | None = None,
    chunk_size: int | None = None,
    cache_dir: str | None = DEFAULT_CACHE_DIR,
    progress: bool = True,
    prompt_len: int = vocab.MAX_PROMPT_LEN,
    subgoal_len: int = vocab.MAX_SUBGOAL_LEN,
    max_subgoals: int = vocab.MAX_SUBGOALS,
) -> BabyAIDemos:
    """Bot demonstrations of ``level_id`` (see the module docstring).

    Args:
      level_id: any registered BabyAI level (``list_levels()``).
      count: E episodes.
      seed: seed block (level seeds :func:`episode_seeds` ``(count, seed)``); ignored
        when ``seeds`` is given.
      seeds: explicit level seeds [E] (distinct non-negative ints).
      max_steps: step cap and padded length T (None: each level's own limit, T the
        longest episode).
      num_workers: worker processes (None: ``os.cpu_count()``; 0: in this process).
      chunk_size: episodes per work item (None: about 4 items per worker, at most 32).
      cache_dir: folder of the ``.npz`` cache (None: no cache).
      progress: show the tqdm bar.
      prompt_len, subgoal_len, max_subgoals: Lp, Ls, S (default: the grammar's maxima).
    Returns:
      :class:`BabyAIDemos`.
    """
    levels.check_level(level_id)
    seeds_arr, seed_label = _seed_list(count, seed, seeds)
    check_int("max_steps", max_steps, 1, none_ok=True)
    num_workers, chunk_size = _pool_sizes(count, num_workers, chunk_size)
    key = cache_key(level_id, seeds_arr, max_steps, prompt_len, subgoal_len, max_subgoals)
    path = cache_path(cache_dir, key, seed_label) if cache_dir is not None else None
    arrays = load_cached(path, key) if path is not None else None
    if arrays is not None:
        return _from_arrays(arrays, key, from_cache=True, seconds=0.0)
    sizes = ("max_steps", "prompt_len", "subgoal_len", "max_subgoals")  # as ints in the key
    runner_kwargs = {**{k: key[k] for k in sizes}, "ties": False}
    t0 = time.perf_counter()
    records = _generate(level_id, seeds_arr, runner_kwargs, num_workers, chunk_size, progress)
    seconds = time.perf_counter() - t0
    arrays = _assemble(records, max_steps)
    if path is not None:
        save_cached(path, arrays, key)
    return _from_arrays(arrays, key, from_cache=False, seconds=seconds)


def demo_stats(demos: BabyAIDemos) -> dict:
    """Summary numbers of a demonstration set (lengths, subgoals, token lengths)."""
    ep = demos.episodes
    lengths = np.asarray(ep.lengths)
    ns = np.asarray(ep.num_subgoals)
    prompt_len = (np.asarray(ep.prompt_tokens) != vocab.PAD).sum(-1)
    sub_len = (np.asarray(ep.subgoal_tokens) != vocab.PAD).sum(-1)
    return {
        "episodes": int(lengths.size),
        "success_rate": float(np.asarray(ep.success).mean()),
        "bot_failed": int(demos.bot_failed.sum()),
        "length_mean": float(lengths.mean()),
        "length_max": int(lengths.max()),
        "subgoals_mean": float(ns.mean()),
        "subgoals_max": int(ns.max()),
        "prompt_len_max": int(prompt_len.max()),
        "subgoal_len_max": int(sub_len.max()),
        "obs_dim": int(np.asarray(ep.obs).shape[-1]),
        "seconds": float(demos.seconds),
    }
