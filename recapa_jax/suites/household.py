"""The MJX household suite as the pipeline sees it (see :mod:`recapa_jax.suites`).

Tasks are reset keys: evaluation task i of seed s resets with ``fold_in(PRNGKey(
eval.key_base + s), i)``, the same tasks for every run and variant of that seed, with the
prompt templates of ``eval.templates`` (the demonstrations: ``env.templates``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from recapa_jax import envs, rollout
from recapa_jax.baselines import ppo as P
from recapa_jax.calibration import step_scores
from recapa_jax.data import demos as demos_lib
from recapa_jax.data.counterfactuals import counterfactual_labels
from recapa_jax.data.negatives import make_hard_negatives
from recapa_jax.envs import tasks
from recapa_jax.inference import make_policy
from recapa_jax.inference.policy import policy_params
from recapa_jax.models import recapa as rm
from recapa_jax.suites.regimes import perturbation_of  # the same for every suite
from recapa_jax.summaries import success_summary

NAME = "household"
neg_fn = make_hard_negatives
summarize_success = success_summary


@functools.lru_cache(maxsize=32)
def model_sizes(env_config) -> dict:
    """The model's data-dependent sizes for an environment config (cached: building the
    MJX model takes seconds)."""
    probe = envs.HouseholdEnv(env_config)
    return dict(
        obs_dim=probe.observation_size,
        num_actions=probe.num_actions,
        vocab_size=tasks.VOCAB_SIZE,
        max_text_len=max(env_config.prompt_len, tasks.SUBGOAL_TEXT_LEN),
        entity_view=envs.household.OBJECT_VIEW_SHAPE if env_config.object_view else (),
    )


def resolve(cfg):
    """Fill the model's data-dependent sizes from the environment."""
    if cfg.model.goal_readout and not cfg.env.object_view:
        raise ValueError(
            "model.goal_readout reads the scene by object type: set env.object_view=true"
        )
    return cfg.replace(model=dataclasses.replace(cfg.model, **model_sizes(cfg.env)))


def eval_env_config(cfg):
    return dataclasses.replace(cfg.env, templates=cfg.eval.templates)


def _oracle_episodes(cfg, count: int, seed: int, progress: bool):
    """``count`` oracle episodes of the training tasks (reset keys of ``seed``), cached."""
    env, cache = envs.HouseholdEnv(cfg.env), demos_lib.cache_dir()
    return demos_lib.generate_demos(
        env, count, seed=seed, chunk=cfg.data.chunk, progress=progress, cache_dir=cache
    )


def demonstrations(cfg, progress: bool = True):
    """``cfg.data.demos`` oracle episodes (seed ``cfg.seed``)."""
    return _oracle_episodes(cfg, cfg.data.demos, cfg.seed, progress)


def save_demonstrations(path: str, episodes, cfg) -> None:
    demos_lib.save_demos(path, episodes, cfg.env, cfg.seed)


# the task family of an episode (its first clause's) and the families' names
episode_family = tasks.episode_family
FAMILY_NAMES = tasks.FAMILIES


def title(cfg) -> str:
    """The results tables' heading."""
    return "ReCAPA on the MJX household suite"


def eval_tasks(cfg) -> np.ndarray:
    """The evaluation tasks of a run: reset keys [N, 2]."""
    return np.asarray(
        demos_lib.reset_keys(cfg.eval.key_base + cfg.seed, np.arange(cfg.eval.episodes))
    )


def calibration_tasks(cfg) -> np.ndarray:
    """The calibration demonstrations' tasks, reset keys [``data.calibration``, 2]."""
    seed = cfg.data.calibration_key_base + cfg.seed  # as calibration_demonstrations
    return np.asarray(demos_lib.reset_keys(seed, np.arange(cfg.data.calibration)))


@functools.lru_cache(maxsize=64)
def _runner(env_config, model, structure, mesh, num_envs):
    # one runner (and one trace budget) per N: another task count is another program
    del num_envs
    env = envs.HouseholdEnv(env_config)
    return rollout.make_runner(env, make_policy(model, structure), env.max_steps, mesh=mesh)


# On the CPU backend the rollout of the default model never returned for 128 tasks at
# once (all XLA threads idle, the result never ready; 32 tasks: 11 s, 64: fine), so CPU
# evaluations run in chunks of at most this many tasks. Episodes are independent (one
# key per task), so the logs are the same as one call's. Divisible by any power-of-two
# device count up to 64, so chunks still split evenly over a mesh.
CPU_CHUNK = 64


def _chunks(n: int) -> list[slice]:
    if jax.default_backend() != "cpu" or n <= CPU_CHUNK:
        return [slice(0, n)]
    return [slice(i, min(i + CPU_CHUNK, n)) for i in range(0, n, CPU_CHUNK)]


def _rollout_in_chunks(env_config, model, structure, mesh, keys, *args, used=None):
    """keys [N, 2] -> StepLogs (NumPy, [N, ...]), chunk by chunk (:func:`_chunks`);
    ``used`` collects the runners called (trace counts)."""
    parts = []
    for sl in _chunks(int(np.shape(keys)[0])):
        chunk = keys[sl]
        runner = _runner(env_config, model, structure, mesh, int(np.shape(chunk)[0]))
        if used is not None and runner not in used:
            used.append(runner)
        parts.append(jax.tree.map(np.asarray, runner(chunk, *args)))
    if len(parts) == 1:
        return parts[0]
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def evaluator(cfg, model, correction, mesh=None):
    """A compiled ``run(params, tasks, perturbation=None) -> StepLogs`` (NumPy, [N, ...];
    default: the clean regime's perturbation), compiled once per (environment, model
    shape, correction structure, mesh, N): parameters, the correction's numbers and the
    perturbation are arguments. On the CPU, more than :data:`CPU_CHUNK` tasks run in
    chunks."""
    env_config, structure = eval_env_config(cfg), correction.structure()
    default = perturbation_of(cfg, "clean")
    used = []

    def run(params, keys, perturbation=None):
        pp = policy_params(params, correction)
        pert = default if perturbation is None else perturbation
        return _rollout_in_chunks(env_config, model, structure, mesh, keys, pp, pert, used=used)

    # traces of the runners this evaluator has called (one per task count)
    run.trace_count = lambda: sum(r.trace_count() for r in used)
    return run


def calibration_demonstrations(cfg, progress: bool = True):
    """``cfg.data.calibration`` oracle episodes drawn apart from the training
    demonstrations and the evaluation tasks (their own reset keys)."""
    return _oracle_episodes(
        cfg, cfg.data.calibration, cfg.data.calibration_key_base + cfg.seed, progress
    )


def ppo_envs(cfg):
    """(train, eval) env configs of the PPO baseline: shaped reward and the task in the
    observation (a flat policy has no prompt encoder)."""
    extra = dict(shaped_reward=True, task_in_obs=True)
    return (
        dataclasses.replace(cfg.env, **extra),
        dataclasses.replace(eval_env_config(cfg), **extra),
    )


def ppo_evaluator(cfg, make_ppo_policy, params):
    """Run a trained brax PPO policy on the evaluation tasks -> StepLogs (NumPy)."""
    _, eval_cfg = ppo_envs(cfg)
    env = P.resolve_env(eval_cfg)
    runner = rollout.make_runner(env, P.ppo_policy(env, make_ppo_policy, params), env.max_steps)
    return jax.tree.map(np.asarray, runner(eval_tasks(cfg)))


def on_policy_episodes(cfg, model, params, correction, num: int, round_: int = 0):
    """The policy's own episodes on fresh training tasks (reset keys of ``30_000 +
    seed``): ``actions`` what it did, ``labels`` what the oracle would have done."""
    idx = np.arange(num) + round_ * 1_000_000
    keys = np.asarray(demos_lib.reset_keys(30_000 + cfg.seed, idx))
    pp = policy_params(params, correction)
    logs = _rollout_in_chunks(cfg.env, model, correction.structure(), None, keys, pp)
    eps = demos_lib.logs_to_episodes(logs)
    labels = np.where(logs.valid, logs.oracle_action, logs.executed).astype(np.int32)
    return eps.replace(labels=labels)


def counterfactual_data(cfg, model, params, correction, progress: bool = True):
    """The forward head's data: the plain policy rolled out on ``train.forward_tasks``
    fresh training tasks (reset keys of ``40_000 + seed``), the second half with errors
    injected (states the expert never visits), every valid step's top-K candidates
    branched (:mod:`recapa_jax.data.counterfactuals`). -> (step scores, labels)."""
    n = cfg.train.forward_tasks
    keys = np.asarray(demos_lib.reset_keys(40_000 + cfg.seed, np.arange(n)))
    off = dataclasses.replace(correction.off(), action_score="subgoal")
    pp = policy_params(params, off)
    perts = [
        rollout.Perturbation(),
        rollout.Perturbation(inject_prob=cfg.train.forward_inject_prob),
    ]
    half = [keys[: n // 2], keys[n // 2 :]]
    parts = [
        _rollout_in_chunks(cfg.env, model, off.structure(), None, k, pp, p)
        for k, p in zip(half, perts, strict=True)
        if len(k)
    ]
    logs = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)
    scores = step_scores(params, model, demos_lib.logs_to_episodes(logs), off, with_state=True)
    horizon = rm.as_model(model).config.forward_horizon
    labels = counterfactual_labels(
        cfg.env, keys, logs.executed, logs.valid, scores["cands"], horizon, progress=progress
    )
    # the offline top-1 is the rollout's choice (up to float ties): a wiring check
    labels["top1_matches_rollout"] = float(
        np.mean(scores["cands"][:, 0] == np.asarray(logs.action)[np.asarray(logs.valid)])
    )
    return scores, labels
