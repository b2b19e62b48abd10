"""From estimated rates to a :class:`LevelResult`: derived numbers, CIs, and why a
number is undefined.

The estimators (:mod:`recapa_jax.metrics.estimators`) return case / control rates
for lags ``1..K`` for the point estimate and for every bootstrap resample. Here
EPR, PAC and their summaries are derived from them replicate by replicate (so a
ratio's CI is the interval of the ratio of resampled rates), and every number
that cannot be reported gets a value of NaN (``null`` in JSON) and a reason:
no case, censoring, no matching control, or too little support for PAC
(:func:`~recapa_jax.metrics.pac_support`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..estimators.bootstrap import percentile_ci
from ..estimators.epr import PreparedLevel
from ..estimators.indicators import CensoringReport, lag_list
from ..estimators.pac import (
    auc_epr,
    auc_pac,
    least_squares_slope,
    pac_ratio,
    pac_slope,
    pac_support,
)
from ..options import MetricsOptions
from .estimates import Estimate, LevelResult

__all__ = ["level_result"]


def _estimates(point, reps, n, reasons, confidence, ci_notes, names):
    """Estimates for ``point [J]`` and replicates ``reps [R, J]`` (NaN where undefined)."""
    lo, hi, frac = percentile_ci(reps, confidence)
    out = []
    for j in range(point.shape[0]):
        reason = reasons[j]
        v = float(point[j]) if reason is None else math.nan
        ci = (float(lo[j]), float(hi[j])) if math.isfinite(v) else (math.nan, math.nan)
        if not math.isfinite(v):
            reason = reason or "undefined"
        elif reps.shape[0] and not math.isfinite(ci[0]):
            reason = (
                f"bootstrap CI undefined: the value is undefined in "
                f"{100 * (1 - frac[j]):.0f}% of resamples"
            )
        elif reps.shape[0] and frac[j] < 1:
            ci_notes.append(
                f"{names[j]}: CI from the {100 * frac[j]:.1f}% of resamples where it is defined"
            )
        out.append(Estimate(v, ci, int(n[j]), reason))
    return out


def _per_window(fn, arr: np.ndarray, windows, K: int) -> np.ndarray:
    """``fn(arr, W)`` for each window, ``[r, len(windows)]``; NaN where ``W > K``."""
    r = arr.shape[0]
    cols = [fn(arr, w) if w <= K else np.full(r, np.nan) for w in windows]
    return np.stack(cols, axis=-1) if cols else np.zeros((r, 0))


def _derived(rates: dict, ks_in, windows, pac_lags, eps: float, K: int) -> dict:
    """EPR / PAC summaries from rates ``[r, K]`` (lags ``1..K``)."""
    q, epr = rates["q"], rates["epr"]
    pr, nan = pac_ratio(q, eps), np.full(q.shape[0], np.nan)
    ki = np.asarray(ks_in, dtype=np.int64) - 1
    fits = bool(pac_lags.size) and int(pac_lags.max()) <= K
    return {
        "q": q,
        "p_ctrl": rates["p_ctrl"],
        "epr": epr,
        "pac_ratio": pr,
        "auc_epr": _per_window(auc_epr, epr, windows, K),
        "auc_pac": _per_window(auc_pac, pr, windows, K),
        "pac_slope": pac_slope(q, pac_lags, eps) if fits else nan,
        "epr_slope": (
            least_squares_slope(np.asarray(ks_in), epr[:, ki]) if len(ks_in) >= 2 else nan
        ),
    }


class _Counts(NamedTuple):
    """Per-lag counts ``[K]`` of the point estimate: observed cases, cases with a matched
    control (EPR), controls."""

    case: np.ndarray
    epr: np.ndarray
    ctrl: np.ndarray


def _count(arr: np.ndarray, k: int, K: int, missing: float = 0.0) -> float:
    """``arr [K]`` at lag ``k`` (``missing`` for a lag beyond ``K``)."""
    return float(arr[k - 1]) if k <= K else missing


class _Reasons:
    """Why each number of a level is undefined (``None``: it is defined)."""

    def __init__(self, level, K, n_cases, point, counts, settings, pac_rule, max_rem):
        self.K, self.n_cases, self.point, self.counts = K, n_cases, point, counts
        self.settings, self.pac_rule, self.max_rem = settings, pac_rule, max_rem
        self.no_cases = f"no episode has an error at level '{level}' (no cases)"

    def q(self, k: int):
        if self.n_cases == 0:
            return self.no_cases
        if k > self.K or not math.isfinite(self.point["q"][k - 1]):
            if _count(self.counts.case, k, self.K) == 0:
                return (
                    f"no case observed at lag {k}: every episode with an error ends before "
                    f"t0+{k} (largest remaining horizon {self.max_rem})"
                )
            return f"q({k}) undefined: IPCW strata with observed cases carry no weight"
        return None

    def p(self, k: int):
        if k <= self.K and math.isfinite(self.point["p_ctrl"][k - 1]):
            return None
        if self.settings["estimator"] == "simple":
            return (
                f"no control step at lag {k} (an error-free prefix step t~ with t~+{k} inside "
                "its episode)"
            )
        return (
            f"no case observed at lag {k} has a matching control "
            f"(match_on={list(self.settings['match_on'])})"
        )

    def epr(self, k: int):
        reason = self.q(k) or self.p(k)  # None only for k <= K
        return reason if reason or math.isfinite(self.point["epr"][k - 1]) else "undefined"

    def pac(self, k: int):
        r = self.q(k)
        if r:
            return r
        r1 = self.q(1)
        if r1:
            return f"q(1) undefined: {r1}"
        if self.pac_rule:
            return self.pac_rule
        if not math.isfinite(self.point["pac_ratio"][k - 1]):
            return "q(1) = 0 (no error right after any first error) and pac_eps = 0"
        return None

    @staticmethod
    def window(fn, name: str, w: int):
        bad = [k for k in range(1, w + 1) if fn(k)]
        return f"{name}_k undefined for k={bad}: {fn(bad[0])}" if bad else None

    def pac_slope(self, pac_lags: np.ndarray):
        bad = [int(d) for d in pac_lags if self.q(int(d))]
        if bad:
            return f"q(D) undefined for D={bad}: {self.q(bad[0])}"
        if self.pac_rule:
            return self.pac_rule
        if not math.isfinite(self.point["pac_slope"]):
            return "ln q(D) undefined (q(D) = 0 with pac_eps = 0)"
        return None

    def epr_slope(self, ks: list):
        if len(ks) < 2:
            return "the EPR slope needs at least two lags"
        bad = [k for k in ks if self.epr(k)]
        return f"EPR_k undefined for k={bad}: {self.epr(bad[0])}" if bad else None


class _Derived(NamedTuple):
    """A level's derived numbers: ``point[key]`` and ``resampled[key]`` (``[R, ...]``),
    for the requested lags ``ks`` of which ``1..K`` were computed. Building estimates
    collects CI remarks in ``ci_notes``."""

    point: dict
    resampled: dict
    ks: list
    K: int
    confidence: float
    ci_notes: list

    @property
    def lag_index(self) -> list[int]:
        return [k - 1 for k in self.ks if k <= self.K]

    def estimates(self, key, n, reasons, names, cols=slice(None)) -> list[Estimate]:
        point, reps = np.atleast_1d(self.point[key])[cols], self.resampled[key]
        reps = (reps[:, None] if reps.ndim == 1 else reps)[:, cols]
        return _estimates(point, reps, n, reasons, self.confidence, self.ci_notes, names)

    def per_lag(self, key: str, counts: np.ndarray, reason, name: str) -> list[Estimate]:
        """One estimate per requested lag (``name`` formats the lag); lags beyond ``K``
        are undefined."""
        n = [_count(counts, k, self.K) for k in self.ks]
        reasons = [reason(k) for k in self.ks]
        names = [name.format(k) for k in self.ks]
        ki = self.lag_index
        m = len(ki)
        out = self.estimates(key, n[:m], reasons[:m], names, ki)
        return out + [
            Estimate(math.nan, (math.nan, math.nan), int(n[j]), reasons[j] or "undefined")
            for j in range(m, len(self.ks))
        ]


def _notes(derived: _Derived, counts, pac_rule, n_cases, options, censor, settings, pt, pac_lags):
    """Remarks on a level's numbers: PAC's support and regularisation, IPCW positivity,
    the censoring guard, unmatched cases, then the CI remarks."""
    notes = []
    eps, q, ks_in = options.pac_eps, derived.point["q"], [i + 1 for i in derived.lag_index]
    if pac_rule and n_cases:
        notes.append(f"PAC_k, AUC-PAC and the PAC slope are not reported: {pac_rule}")
    if not pac_rule and eps > 0 and math.isfinite(q[0]) and q[0] < eps:
        notes.append(
            f"q(1) = {q[0]:.3g} < pac_eps = {eps:g}: PAC_k = q(k) / max(q(1), eps) is regularised"
        )
    if not pac_rule and eps > 0 and pac_lags.size and int(pac_lags.max()) <= derived.K:
        clamped = [int(D) for D in pac_lags if q[D - 1] < eps]  # NaN compares False
        if clamped:
            notes.append(f"PAC slope: ln q(D) floored at ln(pac_eps={eps:g}) for D={clamped}")
    if options.ipcw:
        cov = pt["ipcw_coverage"][0]
        low = [k for k in ks_in if math.isfinite(cov[k - 1]) and cov[k - 1] < 1]
        if low:
            notes.append(
                f"IPCW positivity: at lags {low} some strata have no observed case "
                f"(lowest coverage {min(cov[k - 1] for k in low):.1%} of cases); the estimate "
                "covers the rest"
            )
    if censor.flagged:
        notes.append(
            f"censoring guard: lags/windows {lag_list(censor.flagged)} are not below the "
            f"{censor.quantile:.0%} quantile of T - t0 ({censor.remaining_horizon_q:g}); "
            f"safe up to {censor.max_safe_lag}"
        )
    if settings["estimator"] == "matched":
        case, epr = counts.case, counts.epr
        unmatched = [k for k in ks_in if case[k - 1] > 0 and epr[k - 1] < case[k - 1]]
        if unmatched:
            k = unmatched[0]
            notes.append(
                f"matching: at lags {unmatched} some observed cases have no control "
                f"(k={k}: {int(epr[k - 1])} of {int(case[k - 1])} matched)"
            )
    return notes + list(dict.fromkeys(derived.ci_notes))


def _masked(reps, ests) -> np.ndarray:
    """Replicates ``[R, J]`` with the columns of undefined numbers set to NaN."""
    out = np.array(reps, dtype=np.float64, copy=True)
    out[:, [j for j, est in enumerate(ests[: out.shape[1]]) if not est.defined]] = np.nan
    return out


_PER_LAG = {"epr": "epr", "pac_ratio": "pac_ratio", "case_rate": "q", "control_rate": "p_ctrl"}


def _replicates(derived: _Derived, est: dict) -> dict:
    """The resampled numbers ``[R, ...]`` kept in the result, NaN where undefined."""
    resampled, lag_index = derived.resampled, derived.lag_index
    out = {name: _masked(resampled[key][:, lag_index], est[key]) for name, key in _PER_LAG.items()}
    for key in ("auc_epr", "auc_pac"):
        out[key] = _masked(resampled[key], est[key])
    for key in ("pac_slope", "epr_slope"):
        out[key] = _masked(np.reshape(resampled[key], (-1, 1)), [est[key]])[:, 0]
    return out


def _diagnostics(pt: dict, counts: _Counts, ks: list, K: int) -> dict:
    """Per requested lag: IPCW coverage, matched case rate, controls, observed cases."""
    coverage, matched = pt["ipcw_coverage"][0], pt["q_matched"][0]
    return {
        "ipcw_coverage": {k: _count(coverage, k, K, math.nan) for k in ks},
        "matched_case_rate": {k: _count(matched, k, K, math.nan) for k in ks},
        "n_controls": {k: _count(counts.ctrl, k, K) for k in ks},
        "n_cases_observed": {k: _count(counts.case, k, K) for k in ks},
    }


def _level_estimates(derived: _Derived, counts: _Counts, why: _Reasons, windows, pac_lags) -> dict:
    """Every estimate of a level: per lag (EPR, PAC, q, p_ctrl), per window, the slopes."""
    n_cases = why.n_cases
    est = {
        "epr": derived.per_lag("epr", counts.epr, why.epr, "EPR_{}"),
        "pac_ratio": derived.per_lag("pac_ratio", counts.case, why.pac, "PAC_{}"),
        "q": derived.per_lag("q", counts.case, why.q, "q({})"),
        "p_ctrl": derived.per_lag("p_ctrl", counts.ctrl, why.p, "p_ctrl({})"),
    }
    for key, name, reason in (("auc_epr", "EPR", why.epr), ("auc_pac", "PAC", why.pac)):
        reasons = [why.window(reason, name, w) for w in windows]
        names = [f"AUC-{name}_{w}" for w in windows]
        est[key] = derived.estimates(key, [n_cases] * len(windows), reasons, names)
    slopes = {"pac_slope": ("PAC slope", why.pac_slope(pac_lags))}
    slopes["epr_slope"] = ("EPR slope", why.epr_slope(derived.ks))
    for key, (name, reason) in slopes.items():
        (est[key],) = derived.estimates(key, [n_cases], [reason], [name])
    return est


def level_result(
    level: str,
    prep: PreparedLevel,
    point_rates: dict,
    resampled_rates: dict,
    settings: dict,
    censor: CensoringReport,
    options: MetricsOptions,
    pac_lags: np.ndarray,
    lengths: np.ndarray,
    t0: np.ndarray,
) -> LevelResult:
    """Assemble one level's result.

    Args:
      point_rates: ``[1, K]`` arrays of
        :func:`~recapa_jax.metrics.estimators.epr.estimate_rates` (``K = prep.K``);
        resampled_rates: the same for the resamples, ``[R, K]``.
      pac_lags: ``[D]`` lags of the PAC slope fit.
      lengths: ``[E]`` episode lengths; t0: ``[E]`` case times (``-1`` = no case).

    Returns:
      :class:`LevelResult`; requested lags beyond ``prep.K`` (longer than every
      episode) are undefined.
    """
    K, lags, windows, n_cases = prep.K, list(options.lags), list(options.windows), prep.n_cases
    derive = ([k for k in lags if k <= K], windows, pac_lags, options.pac_eps, K)
    point = {key: v[0] for key, v in _derived(point_rates, *derive).items()}
    derived = _Derived(point, _derived(resampled_rates, *derive), lags, K, options.confidence, [])
    counts = _Counts(point_rates["n_case"][0], point_rates["n_epr"][0], point_rates["n_ctrl"][0])
    n_errors = int(round(point_rates["n_case_errors"][0][0]))
    pac_rule = pac_support(
        int(counts.case[0]), n_errors, options.pac_min_cases, options.pac_min_errors
    )
    remaining = (lengths - 1 - t0)[t0 >= 0]
    why = _Reasons(
        level, K, n_cases, point, counts, settings, pac_rule, int(remaining.max(initial=-1))
    )
    est = _level_estimates(derived, counts, why, windows, pac_lags)
    notes = _notes(
        derived, counts, pac_rule, n_cases, options, censor, settings, point_rates, pac_lags
    )
    return LevelResult(
        level=level,
        n_episodes=prep.n_episodes,
        n_cases=n_cases,
        **{name: dict(zip(lags, est[key], strict=True)) for name, key in _PER_LAG.items()},
        **{key: dict(zip(windows, est[key], strict=True)) for key in ("auc_epr", "auc_pac")},
        pac_slope=est["pac_slope"],
        epr_slope=est["epr_slope"],
        settings={**settings, **{k: v for k, v in prep.info.items() if k.startswith("n_")}},
        censoring=censor,
        diagnostics=_diagnostics(point_rates, counts, lags, K),
        notes=notes,
        replicates=_replicates(derived, est),
    )
