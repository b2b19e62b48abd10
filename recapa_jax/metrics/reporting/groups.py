"""Metrics per group of episodes: task family, horizon or task length (Table 6)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..io.episodes import EpisodeTable, steps_to_episodes
from ..io.tables import metrics_from_steps
from ..options import OptionError

__all__ = ["GroupedResult", "group_metrics"]


@dataclass
class GroupedResult:
    """Metrics per group of episodes (task family, horizon, task-length bin).

    ``groups[label]`` is a :class:`MetricsResult`; ``str()`` gives the paper's
    Table 6 layout (one row per group: PAC slope, AUC-PAC, AUC-EPR).
    """

    by: str
    groups: dict
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "by": self.by,
            "groups": {str(g): r.to_dict() for g, r in self.groups.items()},
            "notes": list(self.notes),
        }

    def __str__(self) -> str:
        out = [f"grouped by {self.by}"]
        levels = dict.fromkeys(lvl for r in self.groups.values() for lvl in r.levels)
        for lvl in levels:  # every group's levels, in order of first appearance
            out.append(f"level '{lvl}'")
            rows = {g: r[lvl] for g, r in self.groups.items() if lvl in r.levels}
            wins = sorted(next(iter(rows.values())).auc_epr)
            names = [f"AUC-PAC_{w}" for w in wins] + [f"AUC-EPR_{w}" for w in wins]
            out.append(
                f"  {'group':<14} {'eps':>6} {'cases':>6}  {'PAC slope [CI]':<26}"
                + "".join(f" {n:<26}" for n in names)
            )
            for g, x in rows.items():
                ests = [x.auc_pac[w] for w in wins] + [x.auc_epr[w] for w in wins]
                out.append(
                    f"  {str(g):<14} {x.n_episodes:>6} {x.n_cases:>6}  {x.pac_slope!s:<26}"
                    + "".join(f" {e!s:<26}" for e in ests)
                )
        out.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(out)


def _bin_labels(values: np.ndarray, edges: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The bin of each value, ``<a``, ``[a,b)`` or ``>=z`` for edges ``a..z``, and its index."""
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 1 or np.any(np.diff(edges) <= 0):
        raise OptionError(f"bins must be strictly increasing edges; got {list(edges)}")
    idx = np.digitize(values, edges)
    names = [f"<{edges[0]:g}"]
    names += [f"[{edges[i]:g},{edges[i + 1]:g})" for i in range(edges.size - 1)]
    names += [f">={edges[-1]:g}"]
    return np.array([names[i] for i in idx]), idx


def group_metrics(
    table,
    *,
    by: str = "category",
    bins: Sequence[float] | None = None,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    **kwargs,
) -> GroupedResult:
    """Metrics per task family, per horizon, or per task-length bin (Table 6).

    Args:
      table: :class:`EpisodeTable` or a dict of per-step columns (names: ``columns``).
      by: ``"category"`` (task family), ``"horizon"``, or ``"length"`` (episode
        length in steps).
      bins: bin edges for ``horizon`` / ``length`` (labels ``[a,b)``); without
        bins every distinct value is its own group.
      **kwargs: everything :func:`metrics_from_steps` takes (``options=``, ``cases=``,
        ``use_context=``, or single settings such as ``k=5``); every group uses the
        same bootstrap seed.

    Returns:
      :class:`GroupedResult` keyed by group label, in sorted order.
    """
    if not isinstance(table, EpisodeTable):
        table = steps_to_episodes(table, columns=columns, levels=levels)
    if by == "length":
        vals = table.lengths
    elif by in ("category", "horizon"):
        if by not in table.context:
            raise OptionError(f"cannot group by {by!r}: the log has no such column")
        vals = np.asarray(table.context[by])
        if vals.ndim != 1:
            raise OptionError(
                f"cannot group by {by!r}: it changes within episodes (grouping needs one value "
                "per episode)"
            )
    else:
        raise OptionError(f"by must be 'category', 'horizon' or 'length'; got {by!r}")
    if bins is not None:
        if not np.issubdtype(np.asarray(vals).dtype, np.number):
            raise OptionError(f"bins need numeric values; '{by}' holds {np.asarray(vals).dtype}")
        labels, order_key = _bin_labels(vals, bins)
    else:
        labels = order_key = np.asarray(vals)
    groups = {}
    key_of = dict(zip(labels.tolist(), np.asarray(order_key).tolist(), strict=True))  # label -> key
    for lab in sorted(key_of, key=key_of.get):
        idx = np.flatnonzero(labels == lab)
        groups[lab] = metrics_from_steps(table.subset(idx), levels=levels, label=str(lab), **kwargs)
    return GroupedResult(by=by, groups=groups)
