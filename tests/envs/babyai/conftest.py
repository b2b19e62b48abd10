"""Helpers for the BabyAI adapter tests (fast: bot episodes of a few levels, seeds
chosen for short episodes; worker processes only where the test is about them)."""

from __future__ import annotations

import numpy as np
import pytest

from recapa_jax.envs.babyai.episode import EpisodeRunner


def _run_bot(runner: EpisodeRunner, seed: int, record: bool = False):
    """Drive ``runner`` with the bot's own actions until the episode ends.

    Returns the list of step infos (and views before each step when ``record``)."""
    runner.reset(seed)
    infos, views = [], []
    while not runner.ended:
        v = runner.view()
        if record:
            views.append(v)
        infos.append(runner.step(int(v["oracle_action"])))
    return (infos, views) if record else infos


@pytest.fixture
def run_bot():
    """``run_bot(runner, seed, record=False)``: a bot episode on an EpisodeRunner."""
    return _run_bot


@pytest.fixture
def rng():
    return np.random.default_rng(0)
