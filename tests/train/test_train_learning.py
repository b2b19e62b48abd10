"""The library's default training config trains on this CPU, compiles once per phase,
writes its logs, and learns the synthetic task: subgoals identified from window
representations and the expert imitated on held-out data."""

import glob
import os

import numpy as np
import pytest

from recapa_jax.train import offline_accuracies


@pytest.mark.slow
def test_default_preset_learns(default_run, synthetic):
    result, _ = default_run
    scores = offline_accuracies(result.params, result.config.model, synthetic["heldout"])
    assert scores["num_windows"] > 500
    assert scores["subgoal_acc"] >= 0.9, scores  # nearest subgoal text of the episode
    assert scores["subgoal_global_acc"] >= 0.9, scores  # nearest among every subgoal text
    assert scores["bc_acc"] >= 0.9, scores  # the action head imitates the expert


@pytest.mark.slow
def test_compiles_once_per_phase(default_run):
    result, _ = default_run
    assert result.trace_counts == {
        "phase 0 train": 1,
        "phase 0 sample": 1,
        "phase 1 train": 1,
        "phase 1 sample": 1,
    }


@pytest.mark.slow
def test_history_logs_and_checkpoints(default_run):
    result, workdir = default_run
    total = result.config.train.total_steps
    assert [s for s, _ in result.history] == list(range(total))
    first, last = result.history[0][1], result.history[-1][1]
    assert "contrast_action" in first and "bc" not in first  # stage 1
    assert {
        "bc",
        "pred_action",
        "pred_subgoal",
        "score_action",
        "score_subgoal",
        "align",
        "subgoal",
        "subgoal_pred",
        "loss",
        "grad_norm",
    } <= set(last)  # stage 2
    assert all(np.isfinite(v) for _, m in result.history for v in m.values())
    assert glob.glob(os.path.join(workdir, "tb", "events.out.tfevents.*"))
    steps = sorted(int(p) for p in os.listdir(os.path.join(workdir, "checkpoints")) if p.isdigit())
    assert steps == [400, 450, 500]  # keep = 3, the final step included
    assert os.path.exists(os.path.join(workdir, "checkpoints", "500", "meta"))
