"""Markdown tables of results: the main job's ``results.md`` (one seed, several runs)
and the ablation tables (one per group, over seeds)."""

from __future__ import annotations


def fmt(d, digits: int = 3) -> str:
    """``{"value": v, "ci": [lo, hi]}`` (one seed) or ``{"mean": m, "ci": ...}`` (over
    seeds) -> ``"v [lo, hi]"``; ``"n/a"`` when undefined, no interval when it has none."""
    if d is None:
        return "n/a"
    v = d.get("value", d.get("mean"))
    if v is None:
        return "n/a"
    ci = d.get("ci") or [None, None]
    if ci[0] is None or ci[1] is None:
        return f"{v:.{digits}f}"
    return f"{v:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def row(label: str, cells) -> str:
    return f"| {label} | " + " | ".join(cells) + " |"


def ledger_cells(ledgers: dict, runs, tier: str, harmful_pct: bool = False) -> list[str]:
    """Per run, a tier's override ledger as ``overrides / fixes / breaks`` (and the breaks
    in % of steps with ``harmful_pct``), the subgoal tier's as ``similarity switches /
    premature / reverted`` (reverted: steps the belief went back, which the switch check
    leaves on); ``-`` when it has none."""
    cells = []
    for r in runs:
        d = ledgers.get(r, {}).get(tier)
        if tier == "subgoal":
            counts = (d["similarity_switches"], d["premature"], d.get("reverted", 0)) if d else ()
            cells.append(" / ".join(map(str, counts)) or "-")
        elif not d or not d["overrides"]:
            cells.append("-")
        else:
            pct = f" ({100 * d['breaks_rate']:.2f}%)" if harmful_pct else ""
            cells.append(f"{d['overrides']} / {d['fixes']} / {d['breaks']}{pct}")
    return cells


def _run_table(summ: dict, mets: dict, paired: dict, ledger: dict) -> list[str]:
    """One regime's table, runs as columns."""
    runs = list(summ)
    lines = ["| | " + " | ".join(runs) + " |", "|---|" + "---|" * len(runs)]
    add = lambda label, cells: lines.append(row(label, cells))
    add("success rate", (fmt(summ[r]["overall"]) for r in runs))
    add(
        "SR minus correction_off (paired)",
        ("-" if r == "correction_off" else fmt(paired.get(r)) for r in runs),
    )
    if "slip" in summ[runs[0]]:  # the slip regime: figures conditional on the slip
        slip = {r: summ[r]["slip"] for r in runs}
        add("episodes slipped", (f"{slip[r]['slipped']}" for r in runs))
        add("SR after the slip (recovery)", (fmt(slip[r]["recovery"]) for r in runs))
        cells = ("-" if r == "correction_off" else fmt(paired[r]["recovery"]) for r in runs)
        add("recovery minus correction_off (slipped in both)", cells)
        for k in ("1", "3", "5"):
            cells = (fmt(slip[r]["metrics"]["action"]["epr"].get(k)) for r in runs)
            add(f"EPR_{k} at the slip (action)", cells)
    for split in ("seen", "held_out"):
        add(f"SR, {split} templates", (fmt(summ[r]["by_template"][split]) for r in runs))
    for f in sorted({f for r in runs for f in summ[r]["by_family"]}):
        add(f"SR, {f}", (fmt(summ[r]["by_family"].get(f)) for r in runs))
    for h in sorted({h for r in runs for h in summ[r]["by_horizon"]}, key=int):
        add(f"SR, horizon {h}", (fmt(summ[r]["by_horizon"].get(h)) for r in runs))
    for level in ("action", "subgoal"):
        for k in ("1", "3", "5", "10"):
            add(f"EPR_{k} ({level})", (fmt(mets[r][level]["epr"].get(k)) for r in runs))
        add(f"PAC slope ({level})", (fmt(mets[r][level]["pac_slope"]) for r in runs))
        add(f"AUC-PAC_5 ({level})", (fmt(mets[r][level]["auc_pac"].get("5")) for r in runs))
    cycled = any(ledger.get(r, {}).get("cycle", {}).get("overrides") for r in runs)
    for tier in ("all_tiers", "action", "trajectory") + (("cycle",) if cycled else ()):
        add(f"overrides / fixes / breaks ({tier})", ledger_cells(ledger, runs, tier))
    add("similarity switches / premature / reverted", ledger_cells(ledger, runs, "subgoal"))
    for tag in summ[runs[0]]["failure_taxonomy"]:
        add(f"failures: {tag}", (str(summ[r]["failure_taxonomy"][tag]) for r in runs))
    return lines


# how main_job_markdown words the rollout checks of the subgoal switch and the override tiers
_SWITCH_COUNTS = "{switches} similarity switches, {caught_up} caught up, {premature} premature"
_OVERRIDE_COUNTS = "{overrides} overrides, {fixes} fixes, {breaks} breaks"


def _model_lines(name: str, offline: dict, cal: dict, fw: dict | None) -> list[str]:
    """A model's offline accuracies, its calibration and (if fitted) its forward head."""
    acc = ", ".join(f"{k} {v:.3f}" for k, v in offline.items() if isinstance(v, float))
    lines = [f"- Model `{name}`: offline accuracies on held-out expert steps: {acc}."]
    if cal.get("calibrated"):
        parts = [
            f"{t} tier {cal[t]['fixes']} fixes / {cal[t]['breaks']} breaks of "
            f"{cal[t]['correct_top1']} correct top-1"
            for t in ("action", "trajectory")
            if t in cal
        ]
        if "subgoal" in cal:
            sub = cal["subgoal"]
            parts.append(
                f"subgoal tier lag {sub['lag']:.3f} (never switching: "
                f"{sub['lag_without_switching']:.3f}), premature {sub['premature']:.3f}"
            )
        lines.append(
            f"  Correction calibrated on {cal['steps']} calibration steps to target "
            f"{cal['target']:.3f}: " + "; ".join(parts) + "."
        )
    else:
        lines.append("  Correction as configured (not calibrated).")
    if fw:
        num = lambda k: "n/a" if fw[k] is None else f"{fw[k]:.3f}"
        lines.append(
            f"  Forward head fitted on {fw['states']} visited states x {fw['candidates']} "
            f"branched candidates ({fw['tasks']} training tasks): held-out BCE "
            f"{num('held_out_bce')} (base rate {num('held_out_bce_base_rate')}); "
            f"AUROC of 'the top-1 is wrong' on {fw['held_out_states']} held-out policy "
            f"states: forward {num('auroc_top1_wrong_forward')}, logit margin "
            f"{num('auroc_top1_wrong_logit_margin')}."
        )
    return lines


def main_job_markdown(payload: dict, title: str) -> str:
    """The main job's ``results.md`` from its ``metrics.json`` ``payload``: the models,
    the rollout checks and a table per regime."""
    lines = [f"# {title}", "", f"Wall time: {payload['wall_seconds']:.0f} s.", ""]
    for name, offline in payload["offline"].items():
        lines += _model_lines(name, offline, payload["calibration"][name], payload["forward"][name])
    rollout_checks = (
        ("Subgoal switch", payload["switch_check"], _SWITCH_COUNTS),
        ("Override tiers", payload["override_check"], _OVERRIDE_COUNTS),
    )
    for label, by_regime, counts in rollout_checks:
        for regime, chk in by_regime.items():
            if chk.get("checked"):
                lines.append(
                    f"- {label}, regime `{regime}`, on the policy's own rollouts of "
                    f"{chk['tasks']} calibration tasks: {counts.format(**chk)} (budget "
                    f"{chk['budget']:.1f}) -> {'kept' if chk['kept'] else 'turned off'}."
                )
    lines += [
        "",
        "Cells: estimate [95% CI]; success rates with a bootstrap over tasks, the paired "
        "difference with a paired bootstrap over the same tasks. Ledger cells: steps a "
        "tier changed the action, of which the oracle says it fixed a wrong one / broke "
        "a right one.",
        "",
    ]
    for regime, summ in payload["success"].items():
        lines += [f"## Regime: {regime}", ""]
        paired = payload["paired_vs_off"].get(regime, {})
        lines += _run_table(summ, payload["metrics"][regime], paired, payload["ledger"][regime])
        lines.append("")
    return "\n".join(lines)


def ablation_markdown(groups: dict, summary: dict, labels: dict, titles: dict, columns, notes):
    """One table per group (rows in the registry's order): ``columns`` is a sequence of
    ``(header, function aggregate -> cell dict)``."""
    lines = ["# ReCAPA ablations on the MJX household suite", ""]
    lines += [f"- {n}" for n in notes] + [""]
    for g, names in groups.items():
        lines += [f"## {titles.get(g, g)}", ""]
        lines.append("| Method | seeds | " + " | ".join(c for c, _ in columns) + " |")
        lines.append("|---|---|" + "---|" * len(columns))
        for n in names:
            a = summary[n]
            cells = [str(len(a["seeds"]))] + [fmt(fn(a)) for _, fn in columns]
            lines.append(row(labels[n], cells))
        lines.append("")
    return "\n".join(lines)
