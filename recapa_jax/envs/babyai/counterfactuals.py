"""Executed counterfactuals on BabyAI: what each candidate action leads to (the forward
head's data; beyond the paper; the household suite's is ``recapa_jax/data/
counterfactuals.py``, with the same labels).

An episode the policy played is replayed from its level seed and its executed actions
(the levels are deterministic: the replay's bot suggestions are returned as a wiring
check against the rollout's). At each picked step, each top-K candidate is executed in a
copy of the episode (``copy.deepcopy`` of the runner: grid, agent and bot), then the bot
acts for ``horizon - 1`` more steps; the label at h = 1..H is whether more clauses are
complete after h steps of the branch than at the state (BabyAI's completions latch, so
nothing is undone). The bot labels training data only: it never acts at evaluation.
Runs in the worker processes (``_worker.py``, command ``"branch"``); no JAX here.
"""

from __future__ import annotations

import copy

import numpy as np
from tqdm.auto import tqdm

from recapa_jax.envs.babyai import _procs
from recapa_jax.envs.babyai.episode import EpisodeRunner


def _branch(runner: EpisodeRunner, action: int, base: int, horizon: int) -> np.ndarray:
    """[H] bool: more clauses done than ``base`` after h + 1 steps of ``action``, then
    the bot, from a copy of ``runner``'s state (the runner itself is left as it was)."""
    r = copy.deepcopy(runner)
    r.oracle.ties = False  # the continuation needs the bot's action, not its ties
    out = np.zeros(horizon, bool)
    for h in range(horizon):
        if r.ended or action < 0:  # ended, or the bot gave up: the outcome stays
            out[h:] = r.done.sum() > base
            break
        r.step(action)
        out[h] = r.done.sum() > base
        action = r.oracle.action
    return out


def branch_episode(runner: EpisodeRunner, seed, executed, steps, candidates, horizon: int):
    """Replay one episode and branch it.

    seed: its level seed; executed [>= max(steps)] its executed actions; steps [n]
    increasing step indices to branch at; candidates [n, K]. -> (progress [n, K, H]
    bool, acceptable [n, 7] bool: the actions the bot accepts at each picked state,
    bot [n] int32: its suggestion there, -1 where the replay had already ended)."""
    steps, candidates = np.asarray(steps, np.int64), np.asarray(candidates, np.int64)
    n, k = candidates.shape
    progress = np.zeros((n, k, horizon), bool)
    acceptable = np.zeros((n, 7), bool)
    bot = np.full(n, -1, np.int32)
    runner.reset(int(seed))
    for j, t in enumerate(steps):
        while runner.t < t and not runner.ended:
            runner.step(int(executed[runner.t]))
        if runner.ended:
            break
        base = int(runner.done.sum())
        bot[j], acceptable[j] = runner.oracle.action, runner.oracle.acceptable()
        for i, c in enumerate(candidates[j]):
            progress[j, i] = _branch(runner, int(c), base, horizon)
    return progress, acceptable, bot


def counterfactual_labels(
    level_id: str,
    runner_kwargs: dict,
    seeds,
    executed,
    steps,
    candidates,
    horizon: int,
    num_workers: int,
    episodes_per_item: int = 2,
    progress: bool = True,
) -> dict:
    """Branch the picked steps of logged episodes (in worker processes).

    seeds [N] level seeds; executed [N, T] the logged executed actions; steps: N
    increasing int arrays (the steps of each episode to branch at; may be empty);
    candidates: N arrays [n_e, K] (the candidates at those steps); runner_kwargs: the
    :class:`EpisodeRunner` arguments the episodes ran with. -> {"progress" [M, K, H],
    "acceptable" [M, K] (the bot accepts the candidate), "bot_action" [M]} over the
    M = sum n_e picked steps in (episode, step) order.
    """
    todo = [e for e in range(len(seeds)) if len(steps[e])]

    def item(es):
        eps = [
            (int(seeds[e]), executed[e][: int(steps[e][-1]) + 1], steps[e], candidates[e])
            for e in es
        ]
        return {"level_id": level_id, "runner": runner_kwargs, "horizon": horizon, "episodes": eps}

    items = [item(todo[i : i + episodes_per_item]) for i in range(0, len(todo), episodes_per_item)]
    sizes = [sum(len(ep[2]) for ep in it["episodes"]) for it in items]
    bar = tqdm(total=sum(sizes), desc="counterfactuals", unit="state", disable=not progress)
    if num_workers == 0:
        runner = EpisodeRunner(level_id, **runner_kwargs)
        results = []
        for it, size in zip(items, sizes, strict=True):
            results.append([branch_episode(runner, *ep, horizon) for ep in it["episodes"]])
            bar.update(size)
    else:
        results = _procs.run_pool("branch", items, num_workers, bar.update, sizes)
    bar.close()
    parts = [r for res in results for r in res]
    cand = np.concatenate([np.asarray(candidates[e], np.int64) for e in todo])
    prog, acc, bot = (np.concatenate([p[i] for p in parts]) for i in range(3))
    return {
        "progress": prog,
        "acceptable": np.take_along_axis(acc, cand, axis=1),
        "bot_action": bot,
    }
