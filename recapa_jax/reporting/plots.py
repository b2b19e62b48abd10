"""Result plots (matplotlib, Agg backend), one convention: a line per run or variant,
its CI as a shaded band of the same colour (:func:`band`), a light grid, the legend
inside, PNG written atomically. The correction trace is the paper's Figure 8 analogue,
PAC against task length its Table 6."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from recapa_jax.files import save_figure  # noqa: E402
from recapa_jax.inference.correction import TIER_NAMES  # noqa: E402


def band(ax, x, value, lo=None, hi=None, label=None):
    """A line with markers and, where given, its CI as a shaded band of the same colour
    (None, an undefined estimate, becomes NaN: a gap)."""
    (line,) = ax.plot(x, np.asarray(value, float), marker="o", label=label)
    if lo is not None and hi is not None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if np.isfinite(lo).any():
            ax.fill_between(x, lo, hi, alpha=0.2, color=line.get_color())
    return line


def _finish(ax, xlabel, ylabel, legend=True):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=7)


def _sr_vs_horizon(cells: dict, path: str, figsize, title: str | None = None) -> str:
    """cells: {line label: {horizon: {"value" or "mean", "ci"}}}: success rate against
    horizon, one band per line."""
    fig, ax = plt.subplots(figsize=figsize)
    for label, by_h in cells.items():
        hs = sorted(by_h, key=int)
        value = [by_h[h].get("value", by_h[h].get("mean")) for h in hs]
        lo, hi = [by_h[h]["ci"][0] for h in hs], [by_h[h]["ci"][1] for h in hs]
        band(ax, [int(h) for h in hs], value, lo, hi, label=label)
    ax.set_ylim(-0.02, 1.02)
    if title is not None:  # over seeds: every horizon ticked
        ticks = sorted({int(h) for by_h in cells.values() for h in by_h})
        if ticks:
            ax.set_xticks(ticks)
        ax.set_title(title, fontsize=8)
    _finish(ax, "horizon (subgoals)", "success rate")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_success_vs_horizon(summaries: dict, path: str) -> str:
    """summaries: {run name: success summary}. Writes a PNG, returns its path."""
    return _sr_vs_horizon({n: s["by_horizon"] for n, s in summaries.items()}, path, (5, 3.5))


def plot_pac_vs_length(grouped: dict, path: str) -> str:
    """grouped: {run name: {horizon: {level: pac_slope dict}}}. Writes a PNG."""
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for ax, level in zip(axes, ("action", "subgoal"), strict=True):
        for name, by_h in grouped.items():
            hs = sorted(by_h, key=int)
            band(ax, [int(h) for h in hs], [by_h[h][level]["value"] for h in hs], label=name)
        ax.set_title(f"{level} level")
        _finish(ax, "task length (subgoals)", "PAC (-slope of ln q)", legend=level == "action")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_correction_trace(logs, episode: int, path: str) -> str:
    """The three alignment scores of one episode over time, decisions marked."""
    valid = np.asarray(logs.valid[episode])
    t = np.arange(valid.sum())
    ex = {k: np.asarray(v[episode])[valid] for k, v in logs.extras.items()}
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, ex["align_action"], label="action: sim(z_hat^s, subgoal)")
    ax.plot(t, ex["align_subgoal"], label="subgoal: sim(window, subgoal)")
    ax2 = ax.twinx()
    ax2.plot(t, ex["align_trajectory"], color="tab:green", label="trajectory: -Sinkhorn")
    ax2.set_ylabel("trajectory score")
    err = np.asarray(logs.error_action[episode])[valid]
    for i in t[err.astype(bool)]:
        ax.axvspan(i - 0.4, i + 0.4, color="red", alpha=0.12)
    for i in t[ex["switched"].astype(bool)]:
        ax.axvline(i, color="k", ls=":", lw=1)
    markers = {1: "o", 2: "x", 3: "s", 4: "^"}
    for code, mk in markers.items():
        sel = ex["tier"] == code
        if sel.any():
            ax.scatter(t[sel], ex["align_action"][sel], marker=mk, s=30, label=TIER_NAMES[code])
    ax.set_title(f"correction trace, episode {episode} (success={bool(logs.success[episode])})")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower left")
    _finish(ax, "step (red: labelled error, dotted: subgoal switch)", "similarity", legend=False)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_success_by_regime(summaries: dict, path: str) -> str:
    """summaries: {regime: {run: success summary}}: grouped bars (runs within regimes)
    with their 95% CIs."""
    regimes = list(summaries)
    runs = list(next(iter(summaries.values())))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(regimes) + 2), 3.6))
    width = 0.8 / max(len(runs), 1)
    x = np.arange(len(regimes))
    for j, run in enumerate(runs):
        cells = [summaries[r][run]["overall"] for r in regimes]
        v = np.array([c["value"] for c in cells], float)  # None -> NaN
        lo, hi = np.array([c["ci"] for c in cells], float).T
        err = np.vstack([np.clip(v - lo, 0, None), np.clip(hi - v, 0, None)])
        ax.bar(x + (j - (len(runs) - 1) / 2) * width, v, width, yerr=err, capsize=2, label=run)
    ax.set_xticks(x)
    ax.set_xticklabels(regimes)
    ax.set_ylim(0, 1.02)
    _finish(ax, "regime", "success rate")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_sr_vs_horizon_over_seeds(summary: dict, names, labels: dict, title: str, path: str):
    """summary: {variant: aggregate over seeds with ``sr_by_horizon``}. Writes a PNG."""
    return _sr_vs_horizon(
        {labels[n]: summary[n]["sr_by_horizon"] for n in names}, path, (5.5, 3.8), title
    )


def plot_epr_over_seeds(summary: dict, names, labels: dict, ks, title: str, path: str):
    """summary: {variant: aggregate with ``epr_<level>`` {k: cell}}. Writes a PNG."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, lv in zip(axes, ("action", "subgoal"), strict=True):
        for n in names:
            cells = [summary[n][f"epr_{lv}"][str(k)] for k in ks]
            lo, hi = [c["ci"][0] for c in cells], [c["ci"][1] for c in cells]
            band(ax, list(ks), [c["mean"] for c in cells], lo, hi, label=labels[n])
        ax.set_title(f"{lv} level", fontsize=9)
        ax.set_xticks(list(ks))
        _finish(ax, "k (steps after the first error)", "EPR_k", legend=lv == "action")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
