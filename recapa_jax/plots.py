"""Result plots of the main job (matplotlib, Agg backend).

- :func:`plot_success_vs_horizon`  success rate against horizon, one line per run
- :func:`plot_pac_vs_length`       PAC (slope) against task length (paper Table 6 analogue)
- :func:`plot_correction_trace`    one episode's three alignment scores over time with
  the correction's decisions marked (paper Figure 8 analogue)

EPR-vs-k and PAC-vs-k curves come from :func:`recapa_jax.metrics.plot_curves`.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from recapa_jax.inference.correction import TIER_NAMES  # noqa: E402


def plot_success_vs_horizon(summaries: dict, path: str) -> str:
    """summaries: {run name: success_summary dict}. Writes a PNG, returns its path."""
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, s in summaries.items():
        hs = sorted(s["by_horizon"], key=int)
        v = np.array([s["by_horizon"][h]["value"] for h in hs], float)
        lo = np.array([s["by_horizon"][h]["ci"][0] for h in hs], float)
        hi = np.array([s["by_horizon"][h]["ci"][1] for h in hs], float)
        x = np.array([int(h) for h in hs])
        ax.plot(x, v, marker="o", label=name)
        ax.fill_between(x, lo, hi, alpha=0.2)
    ax.set_xlabel("horizon (subgoals)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_pac_vs_length(grouped: dict, path: str) -> str:
    """grouped: {run name: {horizon: {level: pac_slope dict}}}. Writes a PNG."""
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for ax, level in zip(axes, ("action", "subgoal"), strict=True):
        for name, by_h in grouped.items():
            hs = sorted(by_h, key=int)
            v = [by_h[h][level]["value"] for h in hs]
            v = np.array([np.nan if x is None else x for x in v], float)
            ax.plot([int(h) for h in hs], v, marker="o", label=name)
        ax.set_title(f"{level} level")
        ax.set_xlabel("task length (subgoals)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("PAC (-slope of ln q)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_correction_trace(logs, episode: int, path: str, action_names=None) -> str:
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
    ax.set_xlabel("step (red: labelled error, dotted: subgoal switch)")
    ax.set_ylabel("similarity")
    ax.set_title(f"correction trace, episode {episode} (success={bool(logs.success[episode])})")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
