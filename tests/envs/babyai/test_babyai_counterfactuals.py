"""BabyAI's executed counterfactuals (the forward head's data) against an independent
path: a fresh runner replayed from the seed to each state, the candidate, then the bot
(no copies), and the same labels from a worker process as in this one."""

from __future__ import annotations

import numpy as np

from recapa_jax.envs.babyai.counterfactuals import branch_episode, counterfactual_labels
from recapa_jax.envs.babyai.episode import EpisodeRunner

LEVEL, SEED, H = "BabyAI-GoToSeq-v0", 3, 4


def _noisy_episode(rng, noisy: int = 10):
    """(executed actions of an episode: a random one a third of the time for ``noisy``
    steps, then the bot's to the end; the steps just before a clause completes)."""
    r = EpisodeRunner(LEVEL)
    r.reset(SEED)
    out, before = [], []
    while not r.ended:
        a = int(rng.integers(7)) if len(out) < noisy and rng.random() < 1 / 3 else r.oracle.action
        done = r.done.sum()
        out.append(a)
        r.step(a)
        if r.done.sum() > done:
            before.append(len(out) - 1)
    return np.asarray(out), np.asarray(before)


def _fresh_labels(executed, t, cand):
    """The reference: a new runner replayed to step t, ``cand``, then the bot."""
    r = EpisodeRunner(LEVEL)
    r.reset(SEED)
    for a in executed[:t]:
        r.step(int(a))
    base, acc, bot = r.done.sum(), r.oracle.acceptable().copy(), r.oracle.action
    out, a = [], cand
    for _ in range(H):
        if not r.ended and a >= 0:
            r.step(int(a))
            a = r.oracle.action
        out.append(r.done.sum() > base)
    return np.asarray(out), acc, bot


def test_branches_equal_fresh_replays_and_leave_the_episode_as_it_was(rng):
    executed, before = _noisy_episode(rng)
    steps = np.unique(np.concatenate([[0, 3, 11], before - 2, before]))
    cands = rng.integers(0, 7, size=(len(steps), 3))
    cands[:, 0] = executed[steps]  # the bot's own action (after the noisy start)
    runner = EpisodeRunner(LEVEL)
    progress, acceptable, bot = branch_episode(runner, SEED, executed, steps, cands, H)
    assert progress.shape == (len(steps), 3, H) and acceptable.shape == (len(steps), 7)
    assert progress[np.searchsorted(steps, before), 0, 0].all()  # the completing steps
    assert not progress.all() and progress[:, 0, -1].sum() >= 2 * len(before)
    for j, t in enumerate(steps):
        for i, c in enumerate(cands[j]):
            ref, acc, b = _fresh_labels(executed, t, int(c))
            np.testing.assert_array_equal(progress[j, i], ref, err_msg=f"step {t} cand {c}")
        np.testing.assert_array_equal(acceptable[j], acc)
        assert bot[j] == b
    assert (np.diff(progress.astype(int), axis=-1) >= 0).all()  # completions latch
    assert runner.t == steps[-1]  # the branches did not move the replayed episode


def test_worker_labels_equal_in_process_labels(rng):
    (a, _), (b, _) = _noisy_episode(rng), _noisy_episode(np.random.default_rng(1))
    executed = np.zeros((2, max(len(a), len(b))), np.int64)
    executed[0, : len(a)], executed[1, : len(b)] = a, b
    steps = [np.asarray([1, 7]), np.asarray([], np.int64)]  # the second: nothing to branch
    cands = [np.asarray([[0, 1], [2, 5]]), np.zeros((0, 2), np.int64)]
    kw = {"max_steps": None}
    here = counterfactual_labels(LEVEL, kw, [SEED, SEED], executed, steps, cands, H, 0)
    there = counterfactual_labels(LEVEL, kw, [SEED, SEED], executed, steps, cands, H, 1)
    assert here["progress"].shape == (2, 2, H) and here["acceptable"].shape == (2, 2)
    for k in here:
        np.testing.assert_array_equal(here[k], there[k], err_msg=k)
    _, acc, bot = _fresh_labels(a, 7, 2)
    assert here["acceptable"][1].tolist() == acc[[2, 5]].tolist() and here["bot_action"][1] == bot
