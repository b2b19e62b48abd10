"""Expert demonstrations: generate (the oracle on a pool of vmapped environments),
cache, save, load.

``generate_demos(env, num_episodes, seed)`` runs the oracle on a pool of ``chunk``
environments in one jitted while loop; a slot whose episode has ended takes the next
episode, so only the episodes' own steps are simulated. It returns
:class:`~recapa_jax.episodes.Episodes`; the same seed gives the same dataset. With
``cache_dir`` the set is kept in one ``.npz`` per :func:`cache_key` (the BabyAI
cache's files and atomic writes). ``save_demos`` / ``load_demos`` write one ``.npz``
with the arrays and the metadata (environment config, seed, package version).
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import hashlib
import json
import os
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np

import recapa_jax
from recapa_jax import compile_cache, envs, rollout
from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs.babyai import demos as babyai_demos
from recapa_jax.envs.config import EnvConfig
from recapa_jax.envs.household import HouseholdEnv
from recapa_jax.episodes import Episodes
from recapa_jax.tracing import count_traces

FORMAT_VERSION = 1


# the Episodes fields that StepLogs holds under the same name
_AS_LOGGED = (
    "obs valid num_subgoals subgoal_tokens prompt_tokens family error_action error_subgoal success"
).split()


def logs_to_episodes(logs: rollout.StepLogs) -> Episodes:
    """StepLogs [N, T] -> Episodes (the model's dataset contract)."""
    return Episodes(
        **{k: getattr(logs, k) for k in _AS_LOGGED},
        actions=logs.executed,
        lengths=logs.valid.sum(-1).astype(jnp.int32),
        subgoal_index=logs.subgoal,
        horizon=logs.num_subgoals,
    )


def reset_keys(seed: int, idx) -> jax.Array:
    """The reset keys of episodes ``idx`` [N] of dataset ``seed``: ``fold_in(PRNGKey(seed),
    i)`` -> [N, 2]. Every task set (demonstrations, calibration, evaluation) is keyed so."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(idx))


# Per-step fields (written at each simulated step; the steps after an episode's end
# repeat its final state: obs and the oracle's action there, the rest 0 / False, as the
# frozen steps of rollout.make_runner) and per-episode fields, both as the Episodes names.
_STEP = ("obs", "actions", "subgoal_index", "error_action", "error_subgoal")
_EPISODE = ("num_subgoals", "subgoal_tokens", "prompt_tokens", "family", "success")


def _slot_step(env, state, action, key, fresh):
    """One slot of the pool: where ``fresh``, restart with ``key``'s episode (reset with
    ``split(key, 3)[0]``, as :func:`rollout.make_runner`); then take ``action``, the
    oracle's. -> (state, the oracle's next action, done, the step's and episode's log)."""

    def oracle(s):
        return oracle_lib.oracle(env.layout, s.pipeline_state)[0]

    s0 = env.reset(jax.random.split(key, 3)[0])
    state, action = jax.tree.map(
        lambda a, c: jnp.where(fresh, a, c), (s0, oracle(s0)), (state, action)
    )
    new = env.step(state, action)
    task, info, next_action = new.pipeline_state.task, new.info, oracle(new)
    log = {n: getattr(task, n) for n in _EPISODE if n != "success"}  # the task's fields
    log.update(
        obs=state.obs,
        actions=action,
        subgoal_index=info["subgoal"],
        error_action=info["error_action"],
        error_subgoal=info["error_subgoal"],
        final_obs=new.obs,
        final_action=next_action,
        success=new.pipeline_state.success,
    )
    return new, next_action, new.done > 0.5, log


@functools.lru_cache(maxsize=8)
def _pool_runner(env_config: EnvConfig, num_slots: int, num_episodes: int):
    """-> jitted ``run(keys [E, 2]) -> dict``: the oracle's episodes of ``keys`` on a
    pool of B = ``num_slots`` vmapped environments, in one ``lax.while_loop`` (one call:
    XLA's CPU thread pool has wedged on a host loop of hundreds of small calls).

    At each step the slots whose episode ended restart with the next episodes
    (:func:`_slot_step`), then every slot takes the oracle's action; so only the
    episodes' own steps are simulated (plus the pool's last, emptying ones), not E x T.
    Returns the ``_STEP`` fields [E, T, ...] (0 after an episode's end), the ``_EPISODE``
    fields [E, ...], ``lengths`` [E], and per episode its final observation
    ``final_obs`` [E, O] and the oracle's action there ``final_action`` [E] (what the
    frozen steps after its end log).
    """
    env = HouseholdEnv(env_config)
    e_total, t_max, b = num_episodes, env.max_steps, num_slots
    step = jax.vmap(functools.partial(_slot_step, env))

    def run(keys):
        state = jax.vmap(env.reset)(keys[:b])  # placeholders: every slot starts fresh
        log = jax.eval_shape(step, state, jnp.zeros(b, jnp.int32), keys[:b], jnp.ones(b, bool))[3]
        log["lengths"] = jax.ShapeDtypeStruct((b,), jnp.int32)

        def zeros(lead, names):
            return {n: jnp.zeros((*lead, *log[n].shape[1:]), log[n].dtype) for n in names}

        step_bufs = zeros((e_total, t_max), _STEP)
        ep_bufs = zeros((e_total,), (*_EPISODE, "final_obs", "final_action", "lengths"))
        slots = (jnp.arange(b), jnp.zeros(b, jnp.int32), jnp.ones(b, bool), jnp.int32(b))
        carry = (state, jnp.zeros(b, jnp.int32), slots, step_bufs, ep_bufs)

        def body(c):
            state, action, (slot_ep, slot_t, fresh, next_ep), step_bufs, ep_bufs = c
            state, action, done, log = step(state, action, keys[jnp.maximum(slot_ep, 0)], fresh)
            live = slot_ep >= 0
            e = jnp.where(live, slot_ep, e_total)  # out of range: dropped
            step_bufs = {n: v.at[e, slot_t].set(log[n], mode="drop") for n, v in step_bufs.items()}
            slot_t = slot_t + live
            log["lengths"] = slot_t
            ended = live & (done | (slot_t >= t_max))
            e_end = jnp.where(ended, slot_ep, e_total)
            ep_bufs = {n: v.at[e_end].set(log[n], mode="drop") for n, v in ep_bufs.items()}
            nxt = next_ep + jnp.cumsum(ended) - 1  # ended slots take episodes in slot order
            fresh = ended & (nxt < e_total)
            slot_ep = jnp.where(ended, jnp.where(fresh, nxt, -1), slot_ep)
            slot_t = jnp.where(ended, 0, slot_t)
            next_ep = next_ep + ended.sum().astype(jnp.int32)
            return state, action, (slot_ep, slot_t, fresh, next_ep), step_bufs, ep_bufs

        c = jax.lax.while_loop(lambda c: (c[2][0] >= 0).any(), body, carry)
        return {**c[3], **c[4]}

    return jax.jit(count_traces(run, 1, "demonstrations"))


def _simulate(env_config: EnvConfig, keys: np.ndarray, chunk: int) -> dict:
    """Oracle episodes of ``keys`` [E, 2] (:func:`_pool_runner` with B = ``chunk``).
    -> the Episodes fields as NumPy arrays [E, T, ...] / [E, ...]."""
    e_total = len(keys)
    out = jax.device_get(_pool_runner(env_config, min(chunk, e_total), e_total)(keys))
    lengths = out.pop("lengths")
    valid = np.arange(out["obs"].shape[1]) < lengths[:, None]
    # the frozen steps after an episode's end repeat its final state (rollout.make_runner)
    out["obs"] = np.where(valid[..., None], out["obs"], out.pop("final_obs")[:, None])
    out["actions"] = np.where(valid, out["actions"], out.pop("final_action")[:, None])
    return dict(out, valid=valid, lengths=lengths, horizon=out["num_subgoals"].copy())


def cache_dir() -> str | None:
    """The demonstrations' cache folder: ``RECAPA_DEMO_CACHE`` if set (``off`` or ``0``
    disables it), else ``$XDG_CACHE_HOME/recapa_jax/demos`` (``~/.cache/...``)."""
    env = os.environ.get("RECAPA_DEMO_CACHE")
    if env is not None:
        return None if env.strip().lower() in compile_cache._OFF else os.path.expanduser(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "recapa_jax", "demos")


def cache_key(env_config: EnvConfig, num_episodes: int, seed: int, chunk: int) -> dict:
    """Everything that determines a demonstration set, JSON-normalised: the environment
    config, E, the seed, the pool size B (it changes the floats' last bits), the backend,
    the jax / jaxlib / mujoco / mujoco-mjx versions and a digest of the code that
    simulates them (``recapa_jax/envs/*.py`` and this module)."""
    code = hashlib.sha256()
    for f in sorted(glob.glob(os.path.join(os.path.dirname(envs.__file__), "*.py"))) + [__file__]:
        with open(f, "rb") as fh:
            code.update(fh.read())
    key = {
        "format": FORMAT_VERSION,
        "level_id": "household",  # babyai.demos.cache_path names files by it
        "count": int(num_episodes),
        "seed": int(seed),
        "chunk": min(int(chunk), int(num_episodes)),
        "env_config": dataclasses.asdict(env_config),
        "backend": jax.default_backend(),
        **{p: metadata.version(p) for p in ("jax", "jaxlib", "mujoco", "mujoco-mjx")},
        "code_sha256": code.hexdigest(),
    }
    return json.loads(json.dumps(key))


def generate_demos(
    env,
    num_episodes: int,
    seed: int = 0,
    chunk: int = 64,
    progress: bool = True,
    cache_dir: str | None = None,
) -> Episodes:
    """Oracle episodes for ``num_episodes`` fresh resets of the HouseholdEnv ``env``
    (episode i: ``fold_in(PRNGKey(seed), i)``), ``chunk`` environments at once ->
    Episodes [E, T = env.max_steps] (NumPy), equal to the logs of
    ``rollout.make_runner(env, rollout.oracle_policy(env), T)`` on the same keys.

    ``cache_dir``: folder of the ``.npz`` cache keyed by :func:`cache_key` (None: no cache;
    :func:`cache_dir` is the default folder), written atomically; an entry that does not
    load (partial, corrupt) is regenerated with one line. ``progress``: print the
    cache-hit line.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    path = None
    if cache_dir is not None:
        key = cache_key(env.config, num_episodes, seed, chunk)
        path = babyai_demos.cache_path(cache_dir, key, f"seed{int(seed)}")
        arrays = babyai_demos.load_cached(path, key)
        if arrays is not None:
            if progress:
                print(f"demonstrations: {num_episodes} episodes loaded from the cache {path}")
            return Episodes(**arrays)
        if os.path.exists(path):
            print(f"demonstrations: cache entry {path} does not load; regenerating it")
    arrays = _simulate(env.config, np.asarray(reset_keys(seed, np.arange(num_episodes))), chunk)
    if path is not None:
        babyai_demos.save_cached(path, arrays, key)
    return Episodes(**arrays)


def save_demos(path: str, episodes: Episodes, env_config: EnvConfig, seed: int, **meta) -> None:
    """Write episodes and their metadata to ``path`` (.npz)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fields = {
        f.name: np.asarray(getattr(episodes, f.name))
        for f in dataclasses.fields(Episodes)
        if getattr(episodes, f.name) is not None
    }
    metadata = {
        "env_config": dataclasses.asdict(env_config),
        "seed": seed,
        "version": recapa_jax.__version__,
        **meta,
    }
    np.savez_compressed(path, __metadata__=np.array(json.dumps(metadata)), **fields)


def load_demos(path: str) -> tuple[Episodes, dict]:
    """Read a file written by :func:`save_demos`. -> (Episodes, metadata)."""
    with np.load(path, allow_pickle=False) as f:
        if "__metadata__" not in f:
            raise ValueError(f"{path} is not a recapa-jax demonstrations file (no metadata)")
        meta = json.loads(str(f["__metadata__"]))
        names = [fl.name for fl in dataclasses.fields(Episodes)]
        missing = [n for n in names if n not in f and n != "labels"]  # labels: optional
        if missing:
            raise ValueError(f"{path} lacks fields {missing}")
        eps = Episodes(**{n: f[n] for n in names if n in f})
    return eps, meta
