"""Summaries of rollout logs (household suite): success rates with 95% bootstrap CIs,
decision counts, the override ledger, and the per-step table of ``steps_<run>.jsonl``
(for ``python -m recapa_jax.metrics``)."""

from __future__ import annotations

import numpy as np

from recapa_jax.envs import tasks, taxonomy
from recapa_jax.inference.correction import TIER_CYCLE, TIER_NAMES
from recapa_jax.metrics.estimators.bootstrap import rate_ci


def step_table(logs) -> dict:
    """Per-step columns [M] for the metrics package (valid steps only)."""
    valid = np.asarray(logs.valid)
    ep, st = np.nonzero(valid)  # row-major, as valid-masked [N, T] arrays are
    return {
        "episode": ep,
        "step": st,
        "error_action": np.asarray(logs.error_action)[valid].astype(np.int64),
        "error_subgoal": np.asarray(logs.error_subgoal)[valid].astype(np.int64),
        "subgoal_id": np.asarray(logs.subgoal)[valid],
        "horizon": np.asarray(logs.num_subgoals)[ep],
        "family": tasks.episode_family(np.asarray(logs.family))[ep],
        "injected": np.asarray(logs.injected)[valid],
        "action": np.asarray(logs.executed)[valid],
    }


def success_summary(logs, seed: int = 0) -> dict:
    """Success rates with CIs, taxonomy counts and correction-decision counts."""
    rng = np.random.default_rng(seed)
    succ, horizon = np.asarray(logs.success), np.asarray(logs.num_subgoals)
    fam0 = tasks.episode_family(np.asarray(logs.family))
    held_out = (np.asarray(logs.template) >= tasks.NUM_TRAIN_TEMPLATES).any(-1)
    out = {"overall": rate_ci(succ, rng)}
    out["by_family"] = {
        tasks.FAMILIES[f]: rate_ci(succ[fam0 == f], rng) for f in np.unique(fam0) if f >= 0
    }
    out["by_horizon"] = {str(int(h)): rate_ci(succ[horizon == h], rng) for h in np.unique(horizon)}
    out["by_template"] = {
        "seen": rate_ci(succ[~held_out], rng),
        "held_out": rate_ci(succ[held_out], rng),
    }
    tags = np.asarray(logs.failure_tag)
    out["failure_taxonomy"] = {name: int((tags == i).sum()) for i, name in enumerate(taxonomy.TAGS)}
    out["failure_taxonomy"]["untagged_failures"] = int(((tags < 0) & ~succ).sum())
    valid = np.asarray(logs.valid)
    out["steps"] = int(valid.sum())
    out["error_rate_action"] = float(np.asarray(logs.error_action)[valid].mean())
    out["error_rate_subgoal"] = float(np.asarray(logs.error_subgoal)[valid].mean())
    if "tier" in logs.extras:
        tier = np.asarray(logs.extras["tier"])[valid]
        out["decisions"] = {name: int((tier == i).sum()) for i, name in enumerate(TIER_NAMES)}
        out["decisions"]["subgoal_switches"] = int(np.asarray(logs.extras["switched"])[valid].sum())
        out["decisions"]["mean_retries"] = float(np.asarray(logs.extras["retries"])[valid].mean())
        out["decisions"]["non_top1"] = int((np.asarray(logs.extras["rank"])[valid] > 0).sum())
    return out


def override_ledger(logs) -> dict:
    """What each correction tier changed, labelled by the oracle (valid steps only).

    Needs ``extras["decision_actions"]`` [N, T, 3] (top-1, action tier's choice, final)
    and ``extras["decision_ok"]`` [N, T, 3] (the oracle accepts it). Per tier: steps it
    changed the action it was given (``overrides``), of which the given action was wrong
    and the new one right (``fixes``), right and wrong (``breaks``), or both wrong
    (``neutral``); all as counts and ``*_rate`` per step. The subgoal tier: forward
    switches by similarity, how many ran ahead of the true subgoal (``premature``), how
    many moved a lagging belief no further than the true subgoal (``caught_up``) and
    the steps it went back one subgoal (``reverted``). Empty when the policy logged no
    decisions.
    """
    ex = logs.extras
    if "decision_actions" not in ex or "decision_ok" not in ex:
        return {}
    valid = np.asarray(logs.valid)
    acts = np.asarray(ex["decision_actions"])[valid]  # [M, 3]
    ok = np.asarray(ex["decision_ok"])[valid]
    steps = int(valid.sum())
    out = {"steps": steps}
    # the cycle tier acts last: its steps' final change is its own, not the trajectory's
    cyc = np.asarray(ex["tier"])[valid] == TIER_CYCLE if "tier" in ex else np.zeros(len(acts), bool)
    for name, a, b, only in (
        ("action", 0, 1, True),
        ("trajectory", 1, 2, ~cyc),
        ("cycle", 1, 2, cyc),
        ("all_tiers", 0, 2, True),
    ):
        over = (acts[:, a] != acts[:, b]) & only
        d = {
            "overrides": int(over.sum()),
            "fixes": int((over & ~ok[:, a] & ok[:, b]).sum()),
            "breaks": int((over & ok[:, a] & ~ok[:, b]).sum()),
            "neutral": int((over & ~ok[:, a] & ~ok[:, b]).sum()),
        }
        out[name] = d | {f"{k}_rate": v / max(steps, 1) for k, v in d.items()}
    if "switch_by_similarity" in ex:
        by_sim = np.asarray(ex["switch_by_similarity"])[valid]
        believed = np.asarray(ex["believed_subgoal"])[valid]
        true = np.asarray(logs.subgoal)[valid]
        out["subgoal"] = {
            "similarity_switches": int(by_sim.sum()),
            "premature": int((by_sim & (believed > true)).sum()),
            "caught_up": int((by_sim & (believed <= true)).sum()),
            "reverted": int(np.asarray(ex["switch_reverted"])[valid].sum()),
            "steps_ahead_of_true_subgoal": int((believed > true).sum()),
            "steps_behind_true_subgoal": int((believed < true).sum()),
        }
    return out
