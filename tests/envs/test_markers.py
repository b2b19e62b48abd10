"""Degraded completion markers (rollout.update_markers): exact when off, dropped markers
never land, delayed ones land exactly d steps late, undone subgoals clear theirs."""

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax.rollout import Perturbation, update_markers


def _run(done_seq, pert, seed=0):
    s = done_seq.shape[1]
    reported = jnp.zeros(s, bool)
    due = jnp.full(s, -1, jnp.int32)
    out = []
    for t, done in enumerate(done_seq):
        reported, due = update_markers(
            reported, due, jnp.asarray(done), t, jax.random.PRNGKey(seed + t), pert.as_arrays()
        )
        out.append(np.asarray(reported))
    return np.array(out)


DONE = np.array(
    [
        [0, 0, 0],
        [1, 0, 0],  # subgoal 0 completes after step 1
        [1, 0, 0],
        [1, 1, 0],  # subgoal 1 after step 3
        [1, 1, 0],
        [1, 1, 0],
        [1, 0, 0],  # subgoal 1 undone after step 6
        [1, 0, 0],
        [1, 1, 1],
        [1, 1, 1],
        [1, 1, 1],
        [1, 1, 1],
    ],
    bool,
)


def test_exact_markers_follow_the_completions():
    np.testing.assert_array_equal(_run(DONE, Perturbation()), DONE)


def test_dropped_markers_never_land():
    got = _run(DONE, Perturbation(marker_drop=1.0))
    assert not got.any()


def test_delayed_markers_land_exactly_d_steps_late():
    d = 2
    got = _run(DONE, Perturbation(marker_delay=1.0, marker_delay_steps=d))
    # subgoal 0: done after step 1 -> shown after step 1 + d
    assert not got[: 1 + d, 0].any() and got[1 + d :, 0].all()
    # subgoal 1: done after step 3 -> shown after step 5, cleared when undone at step 6
    assert not got[:5, 1].any() and got[5, 1] and not got[6:8, 1].any()
    # re-completed after step 8 -> shown again after step 10
    assert not got[8:10, 1].any() and got[10:, 1].all()


def test_probabilities_are_respected_on_average():
    done = np.ones((3, 400), bool)  # 400 subgoals complete at the first step
    done[0] = False
    got = _run(done, Perturbation(marker_drop=0.3, marker_delay=0.2, marker_delay_steps=1))
    shown_now = got[1].mean()
    shown_later = got[2].mean()
    assert abs(shown_now - 0.5) < 0.08 and abs(shown_later - 0.7) < 0.08
