"""The position probe and the first-error counter on hand-built inputs."""

import types

import numpy as np
import pytest

from recapa_jax.probes import (
    action_breakdown,
    first_error_steps,
    position_breakdown,
    step_breakdown,
)


def test_position_breakdown_hand_computed():
    # two episodes: ep 0 steps 0,1,2 (subgoals 0,0,1), ep 1 steps 0,1 (subgoals 0,0)
    s = {
        "episode": np.array([0, 0, 0, 1, 1]),
        "step": np.array([0, 1, 2, 0, 1]),
        "subgoal": np.array([0, 0, 1, 0, 0]),
        "expert": np.array([3, 4, 5, 6, 7]),
        # top-2 candidates; the expert is absent at the last step
        "cands": np.array([[1, 3], [4, 0], [5, 2], [6, 1], [1, 2]]),
        "sim": np.array([[0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [1.0, 0.0]]),
        "traj": np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
    }
    out = position_breakdown(s)
    first = out["first_step"]  # rows 0 and 3
    assert first["steps"] == 2 and first["top1_is_expert"] == 0.5
    assert first["expert_in_top_k"] == 1.0
    w = first["when_expert_in_top_k"]
    assert w["action_sim_argmax_is_expert"] == 0.5  # row 0 right (index 1), row 3 wrong
    assert w["trajectory_argmax_is_expert"] == 0.5  # row 0 wrong, row 3 right
    later = out["later_steps"]  # rows 1, 2, 4
    assert later["steps"] == 3 and later["top1_is_expert"] == pytest.approx(2 / 3)
    assert later["expert_in_top_k"] == pytest.approx(2 / 3)
    assert later["when_expert_in_top_k"]["action_sim_argmax_is_expert"] == 0.5
    # subgoal starts: rows 0, 2 (subgoal changes), 3 (new episode)
    assert out["subgoal_first_step"]["steps"] == 3
    assert out["subgoal_continuing_steps"]["steps"] == 2
    assert out["subgoal_continuing_steps"]["top1_is_expert"] == 0.5


def test_action_breakdown_hand_computed():
    s = {"expert": np.array([2, 2, 2, 0, 1]), "cands": np.array([[2], [0], [0], [0], [2]])}
    out = action_breakdown(s)
    assert out["2"] == {"steps": 3, "recall": pytest.approx(1 / 3), "most_chosen_instead": 0}
    assert out["0"] == {"steps": 1, "recall": 1.0, "most_chosen_instead": None}
    assert out["1"]["recall"] == 0.0 and out["1"]["most_chosen_instead"] == 2


def test_step_breakdown_hand_computed():
    s = {
        "step": np.array([0, 1, 1, 4, 9]),
        "expert": np.array([1, 2, 2, 0, 0]),
        "cands": np.array([[1], [2], [0], [0], [3]]),
    }
    out = step_breakdown(s, edges=(0, 1, 3))
    assert out == {
        "0-0": {"steps": 1, "recall": 1.0},
        "1-2": {"steps": 2, "recall": 0.5},
        "3-inf": {"steps": 2, "recall": 0.5},
    }


def test_first_error_steps_skip_injected_steps():
    ok = np.array(
        [
            [1, 1, 1, 1],  # success
            [0, 1, 1, 1],  # fails, first wrong at 0
            [1, 0, 0, 1],  # wrong at 1 but injected there -> first own wrong at 2
            [1, 1, 1, 1],  # fails with no wrong action
            [1, 1, 1, 0],  # wrong at 3, but the step is not valid
        ],
        bool,
    )
    injected = np.zeros_like(ok)
    injected[2, 1] = True
    valid = np.ones_like(ok)
    valid[4, 3] = False
    logs = types.SimpleNamespace(
        extras={"decision_ok": np.stack([ok, ok, ok], -1)},
        valid=valid,
        injected=injected,
        success=np.array([True, False, False, False, False]),
    )
    out = first_error_steps(logs)
    assert out["failed_episodes"] == 4
    assert out["first_wrong_at_step"] == {"0": 1, "1": 0, "2": 1, "3+": 0, "none": 2}
    # 18 own valid steps (20 - 1 injected - 1 invalid), 16 of them accepted
    assert out["own_steps_acceptable"] == pytest.approx(16 / 18)


def test_first_error_steps_count_confident_first_errors():
    ok = np.array([[1, 0, 1], [0, 1, 1], [1, 1, 0], [1, 1, 1]], bool)
    p_top1 = np.array([[0.9, 0.8, 0.1], [0.3, 0.9, 0.9], [0.9, 0.9, 0.6], [0.2, 0.2, 0.2]])
    logs = types.SimpleNamespace(
        extras={"decision_ok": ok[..., None], "p_top1": p_top1},
        valid=np.ones_like(ok),
        injected=np.zeros_like(ok),
        success=np.array([False, False, False, True]),
    )
    out = first_error_steps(logs, {"action": 0.5, "trajectory": float("inf")})
    # first errors of the failed episodes: (0, 1) p 0.8, (1, 0) p 0.3, (2, 2) p 0.6
    top = out["first_wrong_top1"]
    assert top["episodes"] == 3 and top["median_p_top1"] == pytest.approx(0.6)
    assert top["at_or_above_gate"] == {"action": 2, "trajectory": 0}
    assert "first_wrong_top1" not in first_error_steps(logs)


def test_first_error_steps_after_slip_and_oracle_rank():
    # episode 0: slip at 1, own wrong at 0 (before the slip, ignored) and 3 -> lag 1;
    # episode 1: slip at 0, wrong at 1 -> lag 0; episode 2: no slip (left out);
    # episode 3: slipped and failed with no own wrong step; episode 4: slipped, succeeded
    ok = np.array(
        [[0, 1, 1, 0, 1], [1, 0, 1, 1, 1], [0, 1, 1, 1, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1]],
        bool,
    )
    injected = np.zeros_like(ok)
    injected[0, 1] = injected[1, 0] = injected[3, 2] = injected[4, 1] = True
    cands = np.zeros((5, 5, 3), bool)
    cands[0, 3, 2] = True  # the oracle's action is the third candidate there
    logs = types.SimpleNamespace(
        extras={"decision_ok": ok[..., None], "candidates_ok": cands},
        valid=np.ones_like(ok),
        injected=injected,
        success=np.array([False, False, False, False, True]),
    )
    out = first_error_steps(logs, after_slip=True)
    assert out["slipped_episodes"] == 4 and out["failed_episodes"] == 3
    assert out["first_wrong_at_step"] == {"0": 1, "1": 1, "2": 0, "3+": 0, "none": 1}
    assert out["first_wrong_oracle_rank"] == {"0": 0, "1": 0, "2": 1, "none": 1}
    # without after_slip every failed episode counts, from step 0
    plain = first_error_steps(logs)
    assert plain["failed_episodes"] == 4
    assert plain["first_wrong_at_step"] == {"0": 2, "1": 1, "2": 0, "3+": 0, "none": 1}
