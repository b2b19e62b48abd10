"""Aggregating runs over seeds and tasks, with intervals that respect their range.

Every aggregate is computed from a run's per-task arrays (:func:`run_arrays`), never
from per-seed summary numbers: success rates by a two-level bootstrap over seeds and
tasks (the interval stays in [0, 1]), paired differences on the same tasks and seeds,
EPR_k and AUC-PAC over every seed's episodes pooled (:data:`CI_NOTE`).
"""

from __future__ import annotations

import numpy as np

from recapa_jax import metrics as M
from recapa_jax import suites
from recapa_jax.envs.tasks import episode_family
from recapa_jax.reporting.tables import fmt, ledger_cells, row

EPR_KS = tuple(range(1, 11))
PAC_WINDOW = "5"
LEVELS = ("action", "subgoal")
CI_NOTE = (
    "95% intervals: success rates by a two-level bootstrap over seeds and tasks; paired "
    "differences by a paired two-level bootstrap over the same tasks and seeds; EPR / "
    "AUC-PAC over the pooled episodes of all seeds (bootstrap within seeds)"
)


def run_arrays(logs) -> dict:
    """What aggregates need from one run's StepLogs: per task ``success [N]``,
    ``horizon [N]``, ``family [N]``, ``lengths [N]``; per step ``error_action`` and
    ``error_subgoal`` [N, T] (uint8) and ``subgoal`` [N, T]."""
    valid = np.asarray(logs.valid)
    return {
        "success": np.asarray(logs.success).astype(np.uint8),
        "horizon": np.asarray(logs.num_subgoals).astype(np.int32),
        "family": episode_family(np.asarray(logs.family)).astype(np.int32),
        "lengths": valid.sum(1).astype(np.int32),
        "error_action": np.asarray(logs.error_action).astype(np.uint8),
        "error_subgoal": np.asarray(logs.error_subgoal).astype(np.uint8),
        "subgoal": np.asarray(logs.subgoal).astype(np.int32),
    }


def _cell(agg) -> dict:
    d = agg.to_dict()
    return {"mean": d["value"], "ci": d["ci"], "n": d["n_tasks"], **d}


def _metric_runs(per_seed: list[dict]) -> list[dict]:
    return [
        {
            "errors": {"action": a["error_action"], "subgoal": a["error_subgoal"]},
            "lengths": a["lengths"],
            "subgoal": a["subgoal"],
            "horizon": a["horizon"],
            "category": a["family"],
        }
        for a in per_seed
    ]


def aggregate(
    per_seed: list[dict],
    seeds: list[int],
    reference: list[dict] | None = None,
    resamples: int = 2000,
    seed: int = 0,
) -> dict:
    """Aggregates of one variant over seeds from its per-seed :func:`run_arrays`;
    ``reference`` (the same seeds' arrays of the model it is compared with, same tasks)
    adds the paired success difference ``sr_minus_reference``."""

    def rate(parts):
        return _cell(M.rate_over_seeds(parts, n_resamples=resamples, seed=seed))

    success = [a["success"] for a in per_seed]
    agg: dict = {"seeds": list(seeds), "success_rate": rate(success), "sr_by_horizon": {}}
    for h in sorted({int(h) for a in per_seed for h in np.unique(a["horizon"])}):
        parts = [a["success"][a["horizon"] == h] for a in per_seed]
        agg["sr_by_horizon"][str(h)] = rate([p for p in parts if p.size])
    if reference is not None:
        ref = [r["success"] for r in reference]
        diff = M.paired_difference(ref, success, n_resamples=resamples, seed=seed)
        agg["sr_minus_reference"] = _cell(diff)
    res = M.metrics_over_seeds(
        _metric_runs(per_seed),
        options=M.MetricsOptions(n_resamples=min(resamples, 1000), seed=seed, warn=False),
    ).to_dict()
    for lv in LEVELS:
        d = res[lv]
        agg[f"epr_{lv}"] = {str(k): _est(d["epr"].get(str(k))) for k in EPR_KS}
        agg[f"auc_pac5_{lv}"] = _est(d["auc_pac"].get(PAC_WINDOW))
    return agg


def _est(d) -> dict:
    """A metrics Estimate dict (None: undefined) -> a table cell {"mean", "ci", ...}."""
    d = d or {}
    return {"mean": d.get("value"), "ci": [None, None], **d}


COLUMNS = (
    ("SR", lambda a: a["success_rate"]),
    ("SR minus reference (paired)", lambda a: a.get("sr_minus_reference")),
    ("EPR_10 (action)", lambda a: a["epr_action"]["10"]),
    ("EPR_10 (subgoal)", lambda a: a["epr_subgoal"]["10"]),
    ("AUC-PAC_5 (action)", lambda a: a["auc_pac5_action"]),
    ("AUC-PAC_5 (subgoal)", lambda a: a["auc_pac5_subgoal"]),
)


def _sum_ledgers(per_seed: dict) -> dict:
    """Override ledgers of one run summed over seeds (rates recomputed per step)."""
    steps = sum(int(led.get("steps", 0)) for led in per_seed.values())
    out: dict = {"steps": steps}
    for tier in ("action", "trajectory", "cycle", "all_tiers", "subgoal"):
        parts = [led[tier] for led in per_seed.values() if tier in led]
        if not parts:
            continue
        keys = [k for k in parts[0] if not k.endswith("_rate")]
        d = {k: int(sum(p[k] for p in parts)) for k in keys}
        if tier != "subgoal":
            for k in keys:
                d[f"{k}_rate"] = d[k] / max(steps, 1)
        out[tier] = d
    return out


def seeds_report(arrays: dict, ledgers: dict, seeds: list, cfg, resamples: int = 2000):
    """The main job over seeds. arrays: {regime: {run: {seed: run_arrays}}}; ledgers:
    {regime: {run: {seed: ledger}}}. -> (summary dict, markdown)."""
    summary: dict = {"seeds": list(seeds), "ci": CI_NOTE, "regimes": {}}
    lines = [
        f"# {suites.get(cfg.suite).title(cfg)}, over seeds",
        "",
        f"Seeds {list(seeds)}, preset `{cfg.preset}`, {cfg.eval.episodes} evaluation tasks per "
        f"seed (the same tasks for every run of a seed). {CI_NOTE}.",
        "",
    ]
    for regime, by_run in arrays.items():
        ref = by_run.get("correction_off")
        reg: dict = {}
        for name, per_seed in by_run.items():
            ss = [s for s in seeds if s in per_seed]
            reference = None if ref is None or name == "correction_off" else [ref[s] for s in ss]
            reg[name] = aggregate([per_seed[s] for s in ss], ss, reference, resamples)
            reg[name]["ledger"] = _sum_ledgers(ledgers.get(regime, {}).get(name, {}))
        summary["regimes"][regime] = reg
        runs = list(reg)
        lines += [f"## Regime: {regime}", "", "| | " + " | ".join(runs) + " |"]
        lines.append("|---|" + "---|" * len(runs))
        lines.append(row("success rate", [fmt(reg[r]["success_rate"]) for r in runs]))
        paired = [fmt(reg[r].get("sr_minus_reference")) for r in runs]
        paired = ["-" if r == "correction_off" else c for r, c in zip(runs, paired, strict=True)]
        lines.append(row("SR minus correction_off (paired)", paired))
        for h in sorted({h for r in runs for h in reg[r]["sr_by_horizon"]}, key=int):
            lines.append(
                row(f"SR, horizon {h}", [fmt(reg[r]["sr_by_horizon"].get(h)) for r in runs])
            )
        for lv, ks in (("action", ("1", "3", "10")), ("subgoal", ("1", "3"))):
            for k in ks:
                lines.append(row(f"EPR_{k} ({lv})", [fmt(reg[r][f"epr_{lv}"][k]) for r in runs]))
            lines.append(row(f"AUC-PAC_5 ({lv})", [fmt(reg[r][f"auc_pac5_{lv}"]) for r in runs]))
        summed = {r: reg[r]["ledger"] for r in runs}
        cells = ledger_cells(summed, runs, "all_tiers", harmful_pct=True)
        lines.append(row("overrides / fixes / breaks (harmful % of steps)", cells))
        lines.append(
            row("similarity switches / premature / reverted", ledger_cells(summed, runs, "subgoal"))
        )
        lines.append("")
    return summary, "\n".join(lines)
