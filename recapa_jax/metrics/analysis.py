"""Model comparisons, grouping (family / horizon / task length) and the
matching-robustness report."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .api import metrics_from_arrays
from .bootstrap import percentile_ci
from .epr import CONTEXT_KEYS
from .logs import EpisodeTable, steps_to_episodes
from .results import Estimate, LevelResult, MetricsResult, _num
from .tables import metrics_from_steps

__all__ = [
    "Comparison",
    "GroupedResult",
    "RobustnessReport",
    "compare",
    "group_metrics",
    "matching_robustness",
]

# quantity -> (attribute of LevelResult, display name)
_QUANTITIES = (
    ("epr", "EPR"),
    ("pac_ratio", "PAC"),
    ("auc_epr", "AUC-EPR"),
    ("auc_pac", "AUC-PAC"),
)


def _items(lvl: LevelResult):
    """Yield ``(key, Estimate, replicates [R])`` for every reported number."""
    for attr, disp in _QUANTITIES:
        d = getattr(lvl, attr)
        reps = lvl.replicates.get(attr)
        for j, (k, est) in enumerate(d.items()):
            r = reps[:, j] if reps is not None and reps.size else np.zeros(0)
            yield f"{disp}_{k}", est, r
    for attr, disp in (("pac_slope", "PAC slope"), ("epr_slope", "EPR slope")):
        reps = lvl.replicates.get(attr)
        yield disp, getattr(lvl, attr), (reps if reps is not None else np.zeros(0))


@dataclass
class Comparison:
    """Differences between two models, per level and number.

    ``rows[level][name]`` holds ``{"reference": Estimate, "other": Estimate,
    "difference": Estimate (other - reference), "relative_reduction": Estimate
    ((reference - other) / reference)}``. CIs combine the two models'
    independent bootstraps replicate by replicate.
    """

    reference: str
    other: str
    rows: dict
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "reference": self.reference,
            "other": self.other,
            "difference": "other - reference",
            "relative_reduction": "(reference - other) / reference",
            "levels": {
                lvl: {name: {k: v.to_dict() for k, v in row.items()} for name, row in rows.items()}
                for lvl, rows in self.rows.items()
            },
            "notes": list(self.notes),
        }

    def __str__(self) -> str:
        out = [f"comparison: other={self.other!r} vs reference={self.reference!r}"]
        for lvl, rows in self.rows.items():
            out.append(f"level '{lvl}'")
            out.append(
                f"  {'number':<12} {'reference':>8} {'other':>8}  {'other-ref [CI]':<26} "
                f"{'rel. reduction [CI]':<26}"
            )
            for name, row in rows.items():
                r, o = row["reference"].value, row["other"].value
                out.append(
                    f"  {name:<12} {_f(r):>8} {_f(o):>8}  {row['difference']!s:<26} "
                    f"{row['relative_reduction']!s:<26}"
                )
        out.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(out)


def _f(x):
    return f"{x:.3f}" if math.isfinite(x) else "nan"


def compare(
    reference: MetricsResult, other: MetricsResult, *, confidence: float | None = None
) -> Comparison:
    """Absolute difference and relative reduction of every number, with CIs.

    The two results must come from independent bootstraps with the same number
    of resamples (for the same episodes or the same number of episodes, use
    different seeds, otherwise the replicates are not independent). Episodes of
    the two models are treated as independent samples (no pairing).

    Args:
      reference: the baseline model.
      other: the model compared with it.
      confidence: CI level (default: the reference's).

    Returns:
      :class:`Comparison` (``difference = other - reference``, ``relative_reduction
      = (reference - other) / reference``).
    """
    common = [lvl for lvl in reference.levels if lvl in other.levels]
    if not common:
        raise ValueError(
            f"no common level: reference has {list(reference.levels)}, other {list(other.levels)}"
        )
    rows = {}
    notes = []
    for lvl in common:
        a, b = reference[lvl], other[lvl]
        ra, rb = a.settings["n_resamples"], b.settings["n_resamples"]
        if ra != rb:
            raise ValueError(f"level '{lvl}': resample counts differ ({ra} vs {rb})")
        if a.settings["seed"] == b.settings["seed"] and a.n_episodes == b.n_episodes and ra:
            raise ValueError(
                f"level '{lvl}': both results used seed {a.settings['seed']} on {a.n_episodes} "
                "episodes, so their bootstrap resamples coincide and are not independent; "
                "recompute one with another seed"
            )
        for key in ("estimator", "match_on", "ipcw", "pac_eps", "lags", "windows"):
            if a.settings.get(key) != b.settings.get(key):
                notes.append(
                    f"level '{lvl}': setting '{key}' differs ({a.settings.get(key)} vs "
                    f"{b.settings.get(key)}): use identical definitions for a fair comparison"
                )
        conf = confidence or a.settings["confidence"]
        ia = {name: (est, rep) for name, est, rep in _items(a)}
        out = {}
        for name, est_b, rep_b in _items(b):
            if name not in ia:
                continue
            est_a, rep_a = ia[name]
            d = est_b.value - est_a.value
            with np.errstate(invalid="ignore", divide="ignore"):
                rel = (est_a.value - est_b.value) / est_a.value if est_a.value != 0 else math.nan
                rd = rep_b - rep_a
                rr = np.where(rep_a != 0, (rep_a - rep_b) / np.where(rep_a != 0, rep_a, 1), np.nan)
            lo, hi, _ = percentile_ci(rd[:, None], conf)
            lo2, hi2, _ = percentile_ci(rr[:, None], conf)
            reason_d = est_a.reason or est_b.reason if not math.isfinite(d) else None
            reason_r = reason_d
            if reason_r is None and not math.isfinite(rel):
                reason_r = "the reference value is 0: no relative reduction"
            n = min(est_a.n, est_b.n)
            out[name] = {
                "reference": est_a,
                "other": est_b,
                "difference": Estimate(
                    d,
                    (float(lo[0]), float(hi[0])) if math.isfinite(d) else (math.nan,) * 2,
                    n,
                    reason_d,
                ),
                "relative_reduction": Estimate(
                    rel,
                    (float(lo2[0]), float(hi2[0])) if math.isfinite(rel) else (math.nan,) * 2,
                    n,
                    reason_r,
                ),
            }
        rows[lvl] = out
    return Comparison(reference.label, other.label, rows, list(dict.fromkeys(notes)))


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
        levels = []
        for r in self.groups.values():
            levels.extend(lvl for lvl in r.levels if lvl not in levels)
        for lvl in levels:
            out.append(f"level '{lvl}'")
            wins = None
            for r in self.groups.values():
                if lvl in r.levels:
                    wins = sorted(r[lvl].auc_epr)
                    break
            hdr = f"  {'group':<14} {'eps':>6} {'cases':>6}  {'PAC slope [CI]':<26}"
            for w in wins or []:
                hdr += f" {'AUC-PAC_' + str(w):<26}"
            for w in wins or []:
                hdr += f" {'AUC-EPR_' + str(w):<26}"
            out.append(hdr)
            for g, r in self.groups.items():
                if lvl not in r.levels:
                    continue
                x = r[lvl]
                line = f"  {str(g):<14} {x.n_episodes:>6} {x.n_cases:>6}  {x.pac_slope!s:<26}"
                for w in wins or []:
                    line += f" {x.auc_pac[w]!s:<26}"
                for w in wins or []:
                    line += f" {x.auc_epr[w]!s:<26}"
                out.append(line)
        out.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(out)


def _bin_labels(values: np.ndarray, edges: Sequence[float]) -> np.ndarray:
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 1 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"bins must be strictly increasing edges; got {list(edges)}")
    idx = np.digitize(values, edges)
    names = [f"<{edges[0]:g}"]
    names += [f"[{edges[i]:g},{edges[i + 1]:g})" for i in range(edges.size - 1)]
    names += [f">={edges[-1]:g}"]
    return np.array([names[i] for i in idx])


def group_metrics(
    table,
    *,
    by: str = "category",
    bins: Sequence[float] | None = None,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    min_episodes: int = 1,
    **options,
) -> GroupedResult:
    """Metrics per task family, per horizon, or per task-length bin (Table 6).

    Args:
      table: :class:`EpisodeTable` or a dict of per-step columns.
      by: ``"category"`` (task family), ``"horizon"``, or ``"length"`` (episode
        length in steps).
      bins: bin edges for ``horizon`` / ``length`` (labels ``[a,b)``); without
        bins every distinct value is its own group.
      columns: logical -> actual column names (dict input).
      levels: levels to compute.
      min_episodes: smaller groups are skipped (listed in the notes).
      **options: everything :func:`metrics_from_steps` takes.

    Returns:
      :class:`GroupedResult` keyed by group label, in sorted order.
    """
    if not isinstance(table, EpisodeTable):
        table = steps_to_episodes(table, columns=columns, levels=levels)
    if by == "length":
        vals = table.lengths
    elif by in ("category", "horizon"):
        if by not in table.context:
            raise ValueError(f"cannot group by {by!r}: the log has no such column")
        vals = np.asarray(table.context[by])
        if vals.ndim != 1:
            raise ValueError(
                f"cannot group by {by!r}: it changes within episodes (grouping needs one value "
                "per episode)"
            )
    else:
        raise ValueError(f"by must be 'category', 'horizon' or 'length'; got {by!r}")
    if bins is not None:
        if not np.issubdtype(np.asarray(vals).dtype, np.number):
            raise ValueError(f"bins need numeric values; '{by}' holds {np.asarray(vals).dtype}")
        labels = _bin_labels(vals, bins)
        order_key = np.digitize(vals, np.asarray(bins, dtype=np.float64))
    else:
        labels = np.asarray(vals)
        order_key = labels
    groups = {}
    notes = []
    seen = {}
    for lab, key in zip(labels.tolist(), np.asarray(order_key).tolist(), strict=True):
        seen.setdefault(lab, key)
    seed = options.pop("seed", 0)
    for lab in sorted(seen, key=lambda x: seen[x]):
        idx = np.flatnonzero(labels == lab)
        if idx.size < min_episodes:
            notes.append(f"group {lab!r} skipped: {idx.size} episodes < min_episodes")
            continue
        sub = table.subset(idx)
        groups[lab] = metrics_from_steps(sub, levels=levels, label=str(lab), seed=seed, **options)
    return GroupedResult(by=by, groups=groups, notes=notes)


@dataclass
class RobustnessReport:
    """The matched estimator under several matching choices (Appendix E,
    "verify results are stable to the choice of phi and distance metric").

    ``results[name]`` is a :class:`LevelResult`; ``spread[number]`` the max - min
    over choices; ``stable[number]`` whether every choice lies inside the
    reference choice's CI.
    """

    reference: str
    results: dict
    spread: dict
    stable: dict

    def to_dict(self) -> dict:
        def pick(r: LevelResult):
            d = {f"EPR_{k}": e.to_dict() for k, e in r.epr.items()}
            d.update({f"AUC-EPR_{w}": e.to_dict() for w, e in r.auc_epr.items()})
            keys = ("match_on", "exclude_own_episode", "metric")
            d["settings"] = {k: r.settings[k] for k in keys}
            return d

        return {
            "reference": self.reference,
            "choices": {name: pick(r) for name, r in self.results.items()},
            "spread": {k: _num(v) for k, v in self.spread.items()},
            "stable": dict(self.stable),
        }

    def __str__(self) -> str:
        names = list(self.spread)
        out = [f"matching robustness (reference: {self.reference})"]
        out.append(f"  {'choice':<34}" + "".join(f" {n:>9}" for n in names))
        for name, r in self.results.items():
            vals = _numbers(r)
            out.append(f"  {name:<34}" + "".join(f" {_f(vals[n]):>9}" for n in names))
        out.append(
            f"  {'spread (max - min)':<34}" + "".join(f" {_f(self.spread[n]):>9}" for n in names)
        )
        out.append(
            f"  {'inside reference CI':<34}"
            + "".join(f" {'yes' if self.stable[n] else 'NO':>9}" for n in names)
        )
        return "\n".join(out)


def _numbers(r: LevelResult) -> dict:
    d = {f"EPR_{k}": e.value for k, e in r.epr.items()}
    d.update({f"AUC-EPR_{w}": e.value for w, e in r.auc_epr.items()})
    return d


def _choice_name(match_on, exclude_own, metric) -> str:
    name = "+".join(match_on) if match_on else "none (all controls)"
    if exclude_own:
        name += " [other episodes]"
    if "latent" in match_on:
        name += f" [{metric}]"
    return name


def matching_robustness(
    errors,
    lengths=None,
    *,
    subgoal=None,
    horizon=None,
    category=None,
    latent=None,
    choices: Sequence[Mapping] | None = None,
    **options,
) -> RobustnessReport:
    """Run the matched estimator under several matching choices.

    Args:
      errors: ``[E, T]`` 0/1 errors; lengths: ``[E]``; context as in
        :func:`metrics_from_arrays`.
      choices: list of dicts with ``match_on`` (and optionally
        ``exclude_own_episode``, ``metric``). Default: no matching, each key
        alone, all keys (the reference), all keys + time, all keys from other
        episodes only, and all keys + latent (euclidean and cosine) when latent is given.
      **options: everything :func:`metrics_from_arrays` takes.

    Returns:
      :class:`RobustnessReport`.
    """
    ctx = {"subgoal": subgoal, "horizon": horizon, "category": category}
    given = tuple(k for k in CONTEXT_KEYS if ctx[k] is not None)
    if choices is None:
        choices = [{"match_on": ()}]
        choices += [{"match_on": (k,)} for k in given]
        if len(given) > 1:
            choices.append({"match_on": given})
        choices.append({"match_on": given + ("time",)})
        choices.append({"match_on": given, "exclude_own_episode": True})
        if latent is not None:
            choices.append({"match_on": given + ("latent",), "metric": "euclidean"})
            choices.append({"match_on": given + ("latent",), "metric": "cosine"})
        ref_choice = {"match_on": given}
    else:
        ref_choice = dict(choices[0])
    options = dict(options)
    options.pop("estimator", None)
    level = options.pop("level", "action")
    results = {}
    ref_name = None
    for ch in choices:
        ch = dict(ch)
        mo = tuple(ch.pop("match_on", ()))
        excl = bool(ch.pop("exclude_own_episode", False))
        metric = ch.pop("metric", "euclidean")
        if ch:
            raise ValueError(f"unknown keys in a matching choice: {sorted(ch)}")
        name = _choice_name(mo, excl, metric)
        res = metrics_from_arrays(
            {level: errors},
            lengths,
            estimator="matched",
            match_on=mo,
            exclude_own_episode=excl,
            metric=metric,
            latent=latent if "latent" in mo else None,
            **{k: v for k, v in ctx.items() if v is not None},
            **options,
        )
        results[name] = res[level]
        if (
            mo == tuple(ref_choice.get("match_on", ()))
            and excl == bool(ref_choice.get("exclude_own_episode", False))
            and ref_name is None
        ):
            ref_name = name
    ref_name = ref_name or next(iter(results))
    ref = results[ref_name]
    nums = {name: _numbers(r) for name, r in results.items()}
    keys = list(nums[ref_name])
    spread, stable = {}, {}
    ref_ci = {f"EPR_{k}": e.ci for k, e in ref.epr.items()}
    ref_ci.update({f"AUC-EPR_{w}": e.ci for w, e in ref.auc_epr.items()})
    for key in keys:
        vals = np.array([nums[n][key] for n in nums], dtype=np.float64)
        fin = vals[np.isfinite(vals)]
        spread[key] = float(fin.max() - fin.min()) if fin.size else math.nan
        lo, hi = ref_ci[key]
        stable[key] = bool(fin.size and math.isfinite(lo) and np.all((fin >= lo) & (fin <= hi)))
    return RobustnessReport(reference=ref_name, results=results, spread=spread, stable=stable)
