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


def _row(label: str, cells) -> str:
    return f"| {label} | " + " | ".join(cells) + " |"


def main_job_markdown(summaries: dict, metric_dicts: dict, offline: dict, wall: float) -> str:
    """The main job's table: runs as columns; success rates by template split, family and
    horizon; EPR_k, PAC slope and AUC-PAC_5 at both levels; failure taxonomy counts."""
    lines = ["# ReCAPA on the MJX household suite", ""]
    lines.append(
        f"Wall time: {wall:.0f} s. Offline accuracies on held-out expert steps: "
        + ", ".join(f"{k} {v:.3f}" for k, v in offline.items() if isinstance(v, float))
    )
    lines.append("")
    runs = list(summaries)
    lines.append("| | " + " | ".join(runs) + " |")
    lines.append("|---|" + "---|" * len(runs))
    lines.append(_row("success rate", (fmt(summaries[r]["overall"]) for r in runs)))
    for split in ("seen", "held_out"):
        cells = (fmt(summaries[r]["by_template"][split]) for r in runs)
        lines.append(_row(f"SR, {split} templates", cells))
    fams = sorted({f for r in runs for f in summaries[r]["by_family"]})
    for f in fams:
        lines.append(_row(f"SR, {f}", (fmt(summaries[r]["by_family"].get(f)) for r in runs)))
    hs = sorted({h for r in runs for h in summaries[r]["by_horizon"]}, key=int)
    for h in hs:
        cells = (fmt(summaries[r]["by_horizon"].get(h)) for r in runs)
        lines.append(_row(f"SR, horizon {h}", cells))
    for level in ("action", "subgoal"):
        for k in ("1", "3", "5", "10"):
            cells = (fmt(metric_dicts[r][level]["epr"].get(k)) for r in runs)
            lines.append(_row(f"EPR_{k} ({level})", cells))
        cells = (fmt(metric_dicts[r][level]["pac_slope"]) for r in runs)
        lines.append(_row(f"PAC slope ({level})", cells))
        cells = (fmt(metric_dicts[r][level]["auc_pac"].get("5")) for r in runs)
        lines.append(_row(f"AUC-PAC_5 ({level})", cells))
    for tag in summaries[runs[0]]["failure_taxonomy"]:
        cells = (str(summaries[r]["failure_taxonomy"][tag]) for r in runs)
        lines.append(_row(f"failures: {tag}", cells))
    return "\n".join(lines) + "\n"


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
            lines.append(_row(labels[n], cells))
        lines.append("")
    return "\n".join(lines)
