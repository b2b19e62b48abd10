"""Aggregating per-seed run payloads of one variant into means and intervals over seeds."""

from __future__ import annotations

import math

import numpy as np

EPR_KS = tuple(range(1, 11))
PAC_WINDOW = "5"
LEVELS = ("action", "subgoal")


def t_interval(values, confidence: float = 0.95) -> dict:
    """Mean and Student-t CI over seeds; values may hold None (skipped)."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    n = int(x.size)
    if n == 0:
        return {"mean": None, "ci": [None, None], "n": 0}
    m = float(x.mean())
    if n == 1:
        return {"mean": m, "ci": [None, None], "n": 1}
    h = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return {"mean": m, "ci": [m - h, m + h], "n": n}


def _val(d):
    return None if d is None else d.get("value")


def aggregate(per_seed: list[dict]) -> dict:
    """Per-seed run payloads of one variant -> means and CIs over seeds."""
    agg = {"seeds": [r["seed"] for r in per_seed]}
    agg["success_rate"] = t_interval([_val(r["success"]["overall"]) for r in per_seed])
    hs = sorted({h for r in per_seed for h in r["success"]["by_horizon"]}, key=int)
    agg["sr_by_horizon"] = {
        h: t_interval([_val(r["success"]["by_horizon"].get(h)) for r in per_seed]) for h in hs
    }
    for lv in LEVELS:
        agg[f"epr_{lv}"] = {
            str(k): t_interval(
                [_val(r["metrics"].get(lv, {}).get("epr", {}).get(str(k))) for r in per_seed]
            )
            for k in EPR_KS
        }
        agg[f"auc_pac5_{lv}"] = t_interval(
            [_val(r["metrics"].get(lv, {}).get("auc_pac", {}).get(PAC_WINDOW)) for r in per_seed]
        )
    return agg


COLUMNS = (
    ("SR", lambda a: a["success_rate"]),
    ("EPR_10 (action)", lambda a: a["epr_action"]["10"]),
    ("EPR_10 (subgoal)", lambda a: a["epr_subgoal"]["10"]),
    ("AUC-PAC_5 (action)", lambda a: a["auc_pac5_action"]),
    ("AUC-PAC_5 (subgoal)", lambda a: a["auc_pac5_subgoal"]),
)
