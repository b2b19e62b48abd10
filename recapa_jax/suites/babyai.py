"""The BabyAI suite as the pipeline sees it (see :mod:`recapa_jax.suites`).

Any registered ``BabyAI-*`` level (``cfg.env.level``) through ``minigrid``: the level's
bot is the teacher (demonstrations) and the oracle (per-step labels, the acceptable
actions for error injection and the override ledger), its verifier says when a clause is
complete (:mod:`recapa_jax.envs.babyai`). Episodes step in worker processes, so the
evaluator is the host runner of :mod:`recapa_jax.host_rollout`, not an MJX scan.

Tasks are level seeds, in disjoint blocks of :func:`~recapa_jax.envs.babyai.episode_seeds`
per run seed and role (:func:`seed_block`), so no level seed is shared between roles,
nor between the run seeds of a study. Demonstrations are the bot's successful episodes
within the step cap ``env.max_steps`` (0: each episode's own level limit), cached on
disk.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from recapa_jax import host_rollout, rollout
from recapa_jax.calibration import step_scores
from recapa_jax.data import demos as demos_lib
from recapa_jax.envs import babyai
from recapa_jax.envs.babyai.counterfactuals import counterfactual_labels
from recapa_jax.envs.babyai.planner import KIND_NAMES
from recapa_jax.inference import make_policy
from recapa_jax.inference.policy import policy_params
from recapa_jax.metrics.estimators.bootstrap import rate_ci
from recapa_jax.models import recapa as rm
from recapa_jax.suites.regimes import perturbation_of  # the same for every suite
from recapa_jax.summaries import success_summary

NAME = "babyai"
neg_fn = babyai.make_hard_negatives
ROLES = {"train": 0, "eval": 1, "calibration": 2}


def seed_block(cfg, role: str) -> int:
    """The :func:`~recapa_jax.envs.babyai.episode_seeds` block of a role of this run."""
    return len(ROLES) * int(cfg.seed) + ROLES[role]


def resolve(cfg):
    """Check the level and fill the model's data-dependent sizes (O = 150, 7 actions,
    the BabyAI vocabulary, the longer of the prompt and clause lengths)."""
    babyai.check_level(cfg.env.level)
    sizes = dict(
        obs_dim=babyai.OBS_SIZE,
        num_actions=babyai.NUM_ACTIONS,
        vocab_size=babyai.VOCAB_SIZE,
        max_text_len=max(cfg.env.prompt_len, cfg.env.subgoal_len),
        entity_view=(),
    )
    return cfg.replace(model=dataclasses.replace(cfg.model, **sizes))


@functools.lru_cache(maxsize=64)
def level_limit(level: str, max_subgoals: int) -> int:
    """The longest own step limit an episode of ``level`` can get. minigrid sets it per
    mission at reset: navigations x room_size^2 x rooms, one navigation per clause (two
    for putnext), so at most ``2 * max_subgoals`` (longer missions are refused); a level
    built with a fixed limit keeps that one."""
    env = babyai.make_env(level)  # the sizes are set at construction
    if env.fixed_max_steps:
        return int(env.max_steps)
    return 2 * max_subgoals * env.room_size**2 * env.num_rows * env.num_cols


def step_cap(env_cfg) -> int:
    """The host runner's step bound: ``env.max_steps``, or when 0 a bound on every
    episode's own limit (each episode ends at its own; the runner stops once all did)."""
    if env_cfg.max_steps:
        return int(env_cfg.max_steps)
    return level_limit(env_cfg.level, env_cfg.max_subgoals)


def _env_kwargs(e, *more: str) -> dict:
    """The env section's fields that the demonstrations and the vector env both take."""
    names = ("num_workers", "prompt_len", "subgoal_len", "max_subgoals", *more)
    return {k: getattr(e, k) for k in names} | {"max_steps": e.max_steps or None}


def _generate(cfg, count: int, role: str, progress: bool):
    e = cfg.env
    kw = _env_kwargs(e)
    d = babyai.generate_demos(e.level, count, seed=seed_block(cfg, role), progress=progress, **kw)
    ok = np.asarray(d.episodes.success, bool)
    if ok.sum() < 2:
        raise ValueError(
            f"only {int(ok.sum())} of {count} bot episodes of {e.level} succeeded within "
            f"env.max_steps={e.max_steps}" + (": raise the cap" if e.max_steps else "")
        )
    return jax.tree.map(lambda x: np.asarray(x)[ok], d.episodes)


def demonstrations(cfg, progress: bool = True):
    """The bot's successful episodes among ``cfg.data.demos`` level seeds of the training
    block (T = the longest one when ``env.max_steps`` is 0)."""
    eps = _generate(cfg, cfg.data.demos, "train", progress)
    if eps.lengths.shape[0] <= cfg.data.num_held_out:
        raise ValueError(
            f"{eps.lengths.shape[0]} successful demonstrations leave none to train on after "
            f"holding out {cfg.data.num_held_out}"
        )
    return eps


def calibration_demonstrations(cfg, progress: bool = True):
    """The bot's successful episodes among ``cfg.data.calibration`` level seeds of the
    calibration block (disjoint from training and evaluation)."""
    return _generate(cfg, cfg.data.calibration, "calibration", progress)


def save_demonstrations(path: str, episodes, cfg) -> None:
    """``demos.npz`` (:func:`recapa_jax.data.demos.load_demos`), with suite, level and
    seed block."""
    block = seed_block(cfg, "train")
    demos_lib.save_demos(
        path, episodes, cfg.env, cfg.seed, suite=NAME, level=cfg.env.level, seed_block=block
    )


FAMILY_NAMES = KIND_NAMES


def episode_family(family: np.ndarray) -> np.ndarray:
    """The family of an episode: its first clause's kind (goto, pickup, open, putnext)."""
    return np.asarray(family)[..., 0]


def title(cfg) -> str:
    """The results tables' heading."""
    return f"ReCAPA on BabyAI, {cfg.env.level}"


def eval_tasks(cfg) -> np.ndarray:
    """The evaluation tasks of a run: level seeds [N] int64 of the evaluation block."""
    return babyai.episode_seeds(cfg.eval.episodes, seed_block(cfg, "eval"))


def calibration_tasks(cfg) -> np.ndarray:
    """The calibration block's level seeds [``cfg.data.calibration``], for rollouts of the
    policy itself (the bot's demonstrations keep only its successful ones of these)."""
    return babyai.episode_seeds(cfg.data.calibration, seed_block(cfg, "calibration"))


@functools.lru_cache(maxsize=64)
def _compiled(model, structure, num_envs):
    # one compile (and one trace budget) per N: another task count is another program
    del num_envs
    return host_rollout.compile_policy(make_policy(model, structure))


def venv_factory(env_cfg, marker_seed: int):
    """``make_venv(tasks, perturbation) -> BabyAIVecEnv`` for the host runner: the level,
    the cap and the perturbation's degraded completion markers."""

    def make_venv(tasks, pert: rollout.Perturbation):
        return babyai.BabyAIVecEnv(
            env_cfg.level,
            np.asarray(tasks, np.int64),
            marker_drop_prob=float(pert.marker_drop),
            marker_delay_prob=float(pert.marker_delay),
            marker_delay_steps=int(pert.marker_delay_steps),
            marker_seed=marker_seed,
            **_env_kwargs(env_cfg, "done_ends_episode", "ties"),
        )

    return make_venv


def evaluator(cfg, model, correction, mesh=None):
    """``run(params, tasks, perturbation=None) -> StepLogs`` (NumPy, [N, T] with T the
    steps run; default: the clean regime's perturbation), the policy compiled once per
    (model shape, correction structure, N). ``mesh`` is ignored (the environments step
    on the host). A progress bar over steps when ``cfg.train.progress``."""
    del mesh
    structure = correction.structure()
    default = perturbation_of(cfg, "clean")
    runners, last = {}, {}  # {N: its runner}; the last one run

    def run(params, tasks, perturbation=None):
        n = int(np.shape(tasks)[0])
        if n not in runners:
            runners[n] = host_rollout.make_host_runner(
                venv_factory(cfg.env, cfg.seed),
                _compiled(model, structure, n),
                step_cap(cfg.env),
                perturbation=default,
                key=jax.random.PRNGKey(cfg.eval.key_base + cfg.seed),
                progress=cfg.train.progress,
                desc=f"{cfg.env.level} eval",
            )
        r = last["runner"] = runners[n]
        return r(tasks, policy_params(params, correction), perturbation)

    # traces of the compiled policies this evaluator has used (one per task count)
    run.trace_count = lambda: sum(r.trace_count() for r in runners.values())
    # policy / environment seconds of the last run
    run.timing = lambda: last["runner"].last_timing if last else None
    return run


def on_policy_tasks(cfg, num: int, round_: int = 0) -> np.ndarray:
    """The level seeds [num] of on-policy round ``round_``: the training block's seeds
    after the demonstrations' (so never a demonstration, evaluation or calibration
    task), a fresh stretch per round."""
    start = int(cfg.data.demos) + round_ * num
    return babyai.episode_seeds(start + num, seed_block(cfg, "train"))[start:]


def on_policy_episodes(cfg, model, params, correction, num: int, round_: int = 0):
    """The policy's own episodes on :func:`on_policy_tasks`, each stopped at
    ``train.on_policy_max_steps`` (0: its level limit): ``actions`` what it did,
    ``labels`` what the bot, advising from where the agent really is, would have done.
    Steps from the one where the bot gave up (no label) on are dropped."""
    cap = cfg.train.on_policy_max_steps
    run_cfg = cfg.replace(env=dataclasses.replace(cfg.env, max_steps=cap)) if cap else cfg
    logs = evaluator(run_cfg, model, correction)(params, on_policy_tasks(cfg, num, round_))
    labelled = np.cumprod(np.asarray(logs.oracle_action) >= 0, axis=1).astype(bool)
    valid = np.asarray(logs.valid, bool) & labelled
    eps = demos_lib.logs_to_episodes(logs)
    labels = np.where(valid, logs.oracle_action, 0).astype(np.int32)
    return eps.replace(valid=valid, lengths=valid.sum(1).astype(np.int32), labels=labels)


FORWARD_ROUND = 1_000  # the forward data's on-policy round: seeds no DAgger round reaches
FORWARD_STATES_PER_EPISODE = 16  # branched states drawn per episode (a looping episode
# runs to its level limit: thousands of near-identical states)


def counterfactual_data(cfg, model, params, correction, progress: bool = True):
    """The forward head's data, as the household suite's: the plain policy on
    ``train.forward_tasks`` fresh training tasks (on-policy round :data:`FORWARD_ROUND`;
    the second half with errors injected at ``train.forward_inject_prob``), each cut at
    ``train.on_policy_max_steps`` (0: its level limit); of each episode's valid steps,
    :data:`FORWARD_STATES_PER_EPISODE` drawn at random are branched in the workers
    (:mod:`recapa_jax.envs.babyai.counterfactuals`). -> (step scores, labels)."""
    n, cap = cfg.train.forward_tasks, cfg.train.on_policy_max_steps
    tasks = on_policy_tasks(cfg, n, FORWARD_ROUND)
    off = dataclasses.replace(correction.off(), action_score="subgoal")
    run_cfg = cfg.replace(env=dataclasses.replace(cfg.env, max_steps=cap)) if cap else cfg
    run, e = evaluator(run_cfg, model, off), run_cfg.env
    runner_kwargs = _env_kwargs(e, "done_ends_episode", "ties")
    del runner_kwargs["num_workers"]
    horizon = rm.as_model(model).config.forward_horizon
    rng = np.random.default_rng([cfg.seed, FORWARD_ROUND])
    perts = [
        rollout.Perturbation(),
        rollout.Perturbation(inject_prob=cfg.train.forward_inject_prob),
    ]
    half = (n + 1) // 2
    scores, labels = [], []
    for part, (t, pert) in enumerate(zip((tasks[:half], tasks[half:]), perts, strict=True)):
        if not len(t):
            continue
        logs = run(params, t, pert)
        s = step_scores(params, model, demos_lib.logs_to_episodes(logs), off, with_state=True)
        keep = np.zeros(len(s["episode"]), bool)
        for ep in np.unique(s["episode"]):
            rows = np.flatnonzero(s["episode"] == ep)
            keep[rng.choice(rows, min(len(rows), FORWARD_STATES_PER_EPISODE), replace=False)] = True
        s = {k: v[keep] for k, v in s.items()}  # still in (episode, step) order
        ep, st = s["episode"], s["step"]
        by_ep = [np.flatnonzero(ep == i) for i in range(len(t))]
        lab = counterfactual_labels(
            e.level,
            runner_kwargs,
            t,
            np.asarray(logs.executed),
            [st[r] for r in by_ep],
            [s["cands"][r] for r in by_ep],
            horizon,
            e.num_workers,
            progress=progress,
        )
        # wiring checks: the offline top-1 is the rollout's choice (up to float ties),
        # and the replay reached the rollout's states (the bot suggests the same there)
        lab["top1_matches_rollout"] = np.asarray(logs.action)[ep, st] == s["cands"][:, 0]
        lab["replay_matches_rollout"] = np.asarray(logs.oracle_action)[ep, st] == lab.pop(
            "bot_action"
        )
        s["episode"] = ep + part * half
        scores.append(s)
        labels.append(lab)
    scores = {k: np.concatenate([x[k] for x in scores]) for k in scores[0]}
    labels = {k: np.concatenate([x[k] for x in labels]) for k in labels[0]}
    for k in ("top1_matches_rollout", "replay_matches_rollout"):
        labels[k] = float(labels[k].mean())
    return scores, labels


def summarize_success(logs, seed: int = 0) -> dict:
    """:func:`recapa_jax.summaries.success_summary` with BabyAI's families (the first
    clause's kind: goto, pickup, open, putnext) and the level as the one template split
    (``by_template``: ``seen`` = overall, ``held_out`` undefined)."""
    out = success_summary(logs, seed=seed)
    rng = np.random.default_rng([seed, 1])
    succ = np.asarray(logs.success, bool)
    fam0 = episode_family(logs.family)
    out["by_family"] = {
        KIND_NAMES[f]: rate_ci(succ[fam0 == f], rng) for f in np.unique(fam0) if 0 <= f
    }
    out["by_template"] = {
        "seen": out["overall"],
        "held_out": {"value": None, "ci": [None, None], "n": 0},
    }
    return out
