"""Differences between two models' metrics: absolute difference and relative
reduction of every reported number, with CIs from the two bootstraps."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..estimators.bootstrap import percentile_ci
from .estimates import Estimate, LevelResult, MetricsResult, _fmt

__all__ = ["Comparison", "compare"]

_QUANTITIES = (("epr", "EPR"), ("pac_ratio", "PAC"), ("auc_epr", "AUC-EPR"), ("auc_pac", "AUC-PAC"))


def _items(lvl: LevelResult):
    """Yield ``(key, Estimate, replicates [R])`` for every reported number."""
    for attr, disp in _QUANTITIES:
        d = getattr(lvl, attr)
        reps = lvl.replicates.get(attr, np.zeros((0, 0)))
        for j, (k, est) in enumerate(d.items()):
            if reps.size == 0:
                r = np.zeros(0)
            elif j < reps.shape[1]:
                r = reps[:, j]
            else:  # a lag longer than every episode: no replicate column
                r = np.full(reps.shape[0], np.nan)
            yield f"{disp}_{k}", est, r
    for attr, disp in (("pac_slope", "PAC slope"), ("epr_slope", "EPR slope")):
        yield disp, getattr(lvl, attr), lvl.replicates.get(attr, np.zeros(0))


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
                    f"  {name:<12} {_fmt(r, 8)} {_fmt(o, 8)}  {row['difference']!s:<26} "
                    f"{row['relative_reduction']!s:<26}"
                )
        out.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(out)


def _ci(replicates: np.ndarray, value: float, confidence: float) -> tuple[float, float]:
    if not math.isfinite(value):
        return (math.nan, math.nan)
    lo, hi, _ = percentile_ci(replicates[:, None], confidence)
    return float(lo[0]), float(hi[0])


def _row(est_a: Estimate, rep_a, est_b: Estimate, rep_b, confidence: float) -> dict:
    """One number of both models, their difference and the relative reduction."""
    d = est_b.value - est_a.value
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = (est_a.value - est_b.value) / est_a.value if est_a.value != 0 else math.nan
        rep_d = rep_b - rep_a
        rep_rel = np.where(rep_a != 0, (rep_a - rep_b) / np.where(rep_a != 0, rep_a, 1), np.nan)
    reason_d = None
    if not math.isfinite(d):
        reason_d = "; ".join(
            f"{role}: {est.reason or 'undefined'}"
            for role, est in (("reference", est_a), ("other", est_b))
            if not est.defined
        )
    reason_rel = reason_d
    if reason_rel is None and not math.isfinite(rel):
        reason_rel = "the reference value is 0: no relative reduction"
    n = min(est_a.n, est_b.n)
    return {
        "reference": est_a,
        "other": est_b,
        "difference": Estimate(d, _ci(rep_d, d, confidence), n, reason_d),
        "relative_reduction": Estimate(rel, _ci(rep_rel, rel, confidence), n, reason_rel),
    }


def _check_pair(lvl: str, a: LevelResult, b: LevelResult, notes: list) -> None:
    """The two bootstraps are independent and of one size; differing settings are noted."""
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


def compare(
    reference: MetricsResult, other: MetricsResult, *, confidence: float | None = None
) -> Comparison:
    """Absolute difference and relative reduction of every number, with CIs at
    ``confidence`` (default: the reference's), as a :class:`Comparison`.

    The two results must come from independent bootstraps with the same number
    of resamples (for the same episodes or the same number of episodes, use
    different seeds, otherwise the replicates are not independent). Episodes of
    the two models are treated as independent samples (no pairing).
    """
    common = [lvl for lvl in reference.levels if lvl in other.levels]
    if not common:
        raise ValueError(
            f"no common level: reference has {list(reference.levels)}, other {list(other.levels)}"
        )
    rows, notes = {}, []
    for lvl in common:
        a, b = reference[lvl], other[lvl]
        _check_pair(lvl, a, b, notes)
        conf = confidence or a.settings["confidence"]
        ia = {name: (est, rep) for name, est, rep in _items(a)}
        rows[lvl] = {
            name: _row(*ia[name], est_b, rep_b, conf)
            for name, est_b, rep_b in _items(b)
            if name in ia
        }
    return Comparison(reference.label, other.label, rows, list(dict.fromkeys(notes)))
