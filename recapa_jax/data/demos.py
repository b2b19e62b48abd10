"""Expert demonstrations: generate (vmapped, one jitted scan), save, load.

``generate_demos(env, num_episodes, seed)`` runs the oracle in chunks of
``chunk`` environments (one compiled runner reused for every chunk) with a
progress bar, and returns :class:`~recapa_jax.episodes.Episodes`. The same
seed gives the same dataset. ``save_demos`` / ``load_demos`` write one ``.npz``
with the arrays and the metadata (environment config, seed, package version).
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import recapa_jax
from recapa_jax import rollout
from recapa_jax.envs.config import EnvConfig
from recapa_jax.episodes import Episodes


def logs_to_episodes(logs: rollout.StepLogs) -> Episodes:
    """StepLogs [N, T] -> Episodes (the model's dataset contract)."""
    return Episodes(
        obs=logs.obs,
        actions=logs.executed,
        valid=logs.valid,
        lengths=logs.valid.sum(-1).astype(jnp.int32),
        subgoal_index=logs.subgoal,
        num_subgoals=logs.num_subgoals,
        subgoal_tokens=logs.subgoal_tokens,
        prompt_tokens=logs.prompt_tokens,
        family=logs.family,
        horizon=logs.num_subgoals,
        error_action=logs.error_action,
        error_subgoal=logs.error_subgoal,
        success=logs.success,
    )


def reset_keys(seed: int, idx) -> jax.Array:
    """The reset keys of episodes ``idx`` [N] of dataset ``seed``: ``fold_in(PRNGKey(seed),
    i)`` -> [N, 2]. Every task set (demonstrations, calibration, evaluation) is keyed so."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(idx))


def generate_demos(
    env,
    num_episodes: int,
    seed: int = 0,
    chunk: int = 64,
    inject_prob: float = 0.0,
    progress: bool = True,
) -> Episodes:
    """Oracle episodes for ``num_episodes`` fresh resets.

    Args:
      env: a HouseholdEnv.
      num_episodes: E.
      seed: dataset seed (episode i uses ``fold_in(PRNGKey(seed), i)``).
      chunk: environments simulated at once.
      inject_prob: per-step probability of a perturbing wrong action (the oracle
        then recovers; 0 gives clean expert data).
    Returns:
      Episodes with leading [E, T], T = env.max_steps.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    chunk = min(chunk, num_episodes)
    runner = rollout.make_runner(
        env,
        rollout.oracle_policy(env),
        env.max_steps,
        rollout.Perturbation(inject_prob=inject_prob),
    )
    parts = []
    bar = tqdm(total=num_episodes, desc="demonstrations", unit="ep", disable=not progress)
    for start in range(0, num_episodes, chunk):
        idx = np.arange(start, start + chunk)
        logs = runner(reset_keys(seed, idx))
        parts.append(jax.tree.map(np.asarray, logs_to_episodes(logs)))
        bar.update(min(chunk, num_episodes - start))
    bar.close()
    eps = jax.tree.map(lambda *xs: np.concatenate(xs)[:num_episodes], *parts)
    return eps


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
        optional = {"labels"}
        missing = [n for n in names if n not in f and n not in optional]
        if missing:
            raise ValueError(f"{path} lacks fields {missing}")
        eps = Episodes(**{n: f[n] for n in names if n in f})
    return eps, meta
