"""EPR-vs-k and PAC-vs-k curves with CI bands, several models overlaid.

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend
change), so it is safe inside other programs and on machines without a display.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

from ...files import atomic_path
from .estimates import LevelResult, MetricsResult

__all__ = ["plot_curves"]


def _as_results(results) -> list[MetricsResult]:
    if isinstance(results, (MetricsResult, LevelResult)):
        results = [results]
    out = []
    for r in results:
        if isinstance(r, LevelResult):
            r = MetricsResult(levels={r.level: r}, label=r.level)
        if not isinstance(r, MetricsResult):
            raise ValueError(
                f"plot_curves takes MetricsResult / LevelResult objects; got {type(r)}"
            )
        out.append(r)
    if not out:
        raise ValueError("plot_curves: no result to plot")
    return out


def plot_curves(
    results,
    path,
    *,
    labels: Sequence[str] | None = None,
    levels: Sequence[str] | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> str:
    """Draw EPR_k and PAC_k against k with CI bands, one row per level, one line per
    result (a :class:`MetricsResult` / :class:`LevelResult` or a list of them), into
    ``path`` (``.png``, ``.pdf``, ``.svg``; written atomically), which is returned.

    ``labels``: legend names (default: each result's label); ``levels``: default every
    level of the first result.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    res = _as_results(results)
    if labels is not None and len(labels) != len(res):
        raise ValueError(f"{len(labels)} labels for {len(res)} results")
    names = list(labels) if labels is not None else [r.label for r in res]
    levels = list(levels) if levels is not None else list(res[0].levels)
    fig = Figure(figsize=(10, 3.4 * len(levels)), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(levels), 2, squeeze=False)
    for row, lvl in enumerate(levels):
        for col, (attr, ylabel) in enumerate((("epr", "EPR$_k$"), ("pac_ratio", "PAC$_k$"))):
            ax = axes[row][col]
            for r, name in zip(res, names, strict=True):
                if lvl not in r.levels:
                    continue
                d = getattr(r[lvl], attr)
                ks = sorted(d)
                v = [d[k].value for k in ks]
                lo = [d[k].ci[0] for k in ks]
                hi = [d[k].ci[1] for k in ks]
                (line,) = ax.plot(ks, v, marker="o", ms=3, label=name)
                if any(math.isfinite(x) for x in lo):
                    ax.fill_between(ks, lo, hi, alpha=0.2, color=line.get_color(), lw=0)
            if attr == "epr":
                ax.axhline(0.0, color="0.6", lw=0.8)
            else:
                ax.axhline(1.0, color="0.6", lw=0.8, ls="--")
            ax.set_xlabel("lag k")
            ax.set_ylabel(ylabel)
            ax.set_title(f"{ylabel} ({lvl} level)")
            ax.grid(alpha=0.3)
            if len(res) > 1 or col == 0:
                ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    ext = os.path.splitext(os.fspath(path))[1].lstrip(".") or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=ext)
    return os.fspath(path)
