"""The override ledger on hand-built logs: every count by hand."""

from types import SimpleNamespace

import numpy as np

from recapa_jax.reporting.tables import ledger_cells
from recapa_jax.summaries import override_ledger


def test_subgoal_switches_are_split_into_caught_up_and_premature():
    # one episode of 6 steps (the last padding); true subgoal 0 0 1 1 2 -
    valid = np.array([[1, 1, 1, 1, 1, 0]], bool)
    true = np.array([[0, 0, 1, 1, 2, 2]])
    believed = np.array([[0, 1, 1, 2, 2, 2]])
    # switches by similarity at steps 1 (0 -> 1, ahead), 3 (1 -> 2, ahead), 4 (none) and
    # a switch at the padding step (ignored); step 2: the marker moved the truth up
    by_sim = np.array([[0, 1, 0, 1, 0, 1]], bool)
    reverted = np.zeros_like(by_sim)
    acts = np.zeros((1, 6, 3), int)
    ok = np.ones((1, 6, 3), bool)
    logs = SimpleNamespace(
        valid=valid,
        subgoal=true,
        extras=dict(
            decision_actions=acts,
            decision_ok=ok,
            switch_by_similarity=by_sim,
            believed_subgoal=believed,
            switch_reverted=reverted,
        ),
    )
    sub = override_ledger(logs)["subgoal"]
    assert sub["similarity_switches"] == 2 and sub["premature"] == 2 and sub["caught_up"] == 0
    # a lagging belief (a dropped marker): the switch at step 4 lands on the true subgoal
    logs.extras["believed_subgoal"] = np.array([[0, 0, 0, 1, 2, 2]])
    logs.extras["switch_by_similarity"] = np.array([[0, 0, 0, 1, 1, 0]], bool)
    sub = override_ledger(logs)["subgoal"]
    assert sub["similarity_switches"] == 2 and sub["caught_up"] == 2 and sub["premature"] == 0
    assert sub["steps_behind_true_subgoal"] == 1 and sub["steps_ahead_of_true_subgoal"] == 0
    # a step back (e.g. the markers fell back after a slip undid a subgoal) is counted and
    # shown, also when no forward switch happened (the switch check leaves it on)
    logs.extras["switch_by_similarity"] = np.zeros_like(by_sim)
    logs.extras["switch_reverted"] = np.array([[0, 0, 1, 0, 0, 1]], bool)
    sub = override_ledger(logs)["subgoal"]
    assert sub["similarity_switches"] == 0 and sub["reverted"] == 1
    cells = ledger_cells({"on": {"subgoal": sub}, "off": {}}, ["on", "off"], "subgoal")
    assert cells == ["0 / 0 / 1", "-"]


def test_the_cycle_tiers_changes_are_its_own():
    from recapa_jax.inference.correction import TIER_CYCLE, TIER_TRAJECTORY

    # 4 steps (top-1, action tier's choice, final); the last step is padding
    acts = np.array([[[0, 0, 1], [0, 0, 2], [0, 3, 3], [0, 0, 1]]])
    ok = np.array([[[1, 1, 0], [0, 0, 1], [0, 1, 1], [1, 1, 1]]], bool)
    tier = np.array([[TIER_CYCLE, TIER_TRAJECTORY, 1, TIER_CYCLE]])
    logs = SimpleNamespace(
        valid=np.array([[1, 1, 1, 0]], bool),
        extras=dict(decision_actions=acts, decision_ok=ok, tier=tier),
    )
    led = override_ledger(logs)
    pick = lambda d: (d["overrides"], d["fixes"], d["breaks"])  # noqa: E731
    assert pick(led["cycle"]) == (1, 0, 1)  # step 0: a right top-1 left for a wrong one
    assert pick(led["trajectory"]) == (1, 1, 0)  # step 1
    assert pick(led["action"]) == (1, 1, 0)  # step 2
    assert pick(led["all_tiers"]) == (3, 2, 1)
