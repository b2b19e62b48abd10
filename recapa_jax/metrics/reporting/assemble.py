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
        if not math.isfinite(v):
            lo_j = hi_j = math.nan
            if reason is None:
                reason = "undefined"
        else:
            lo_j, hi_j = float(lo[j]), float(hi[j])
            if reps.shape[0] == 0:
                pass
            elif not math.isfinite(lo_j):
                reason = (
                    f"bootstrap CI undefined: the value is undefined in "
                    f"{100 * (1 - frac[j]):.0f}% of resamples"
                )
            elif frac[j] < 1:
                ci_notes.append(
                    f"{names[j]}: CI from the {100 * frac[j]:.1f}% of resamples where it is defined"
                )
        out.append(Estimate(v, (lo_j, hi_j), int(n[j]), reason))
    return out


def _per_window(fn, arr: np.ndarray, windows, K: int) -> np.ndarray:
    """``fn(arr, W)`` for each window, ``[r, len(windows)]``; NaN where ``W > K``."""
    r = arr.shape[0]
    cols = [fn(arr, w) if w <= K else np.full(r, np.nan) for w in windows]
    return np.stack(cols, axis=-1) if cols else np.zeros((r, 0))


def _derived(d: dict, ks_in, windows, pac_lags, eps: float, K: int) -> dict:
    """EPR / PAC summaries from rates ``[r, K]`` (lags ``1..K``)."""
    q, epr = d["q"], d["epr"]
    r = q.shape[0]
    pr = pac_ratio(q, eps)
    nan = np.full(r, np.nan)
    ki = np.asarray(ks_in, dtype=np.int64) - 1
    fits = bool(pac_lags.size) and int(pac_lags.max()) <= K
    return {
        "q": q,
        "p_ctrl": d["p_ctrl"],
        "epr": epr,
        "pac_ratio": pr,
        "auc_epr": _per_window(auc_epr, epr, windows, K),
        "auc_pac": _per_window(auc_pac, pr, windows, K),
        "pac_slope": pac_slope(q, pac_lags, eps) if fits else nan,
        "epr_slope": (
            least_squares_slope(np.asarray(ks_in), epr[:, ki]) if len(ks_in) >= 2 else nan
        ),
    }


def level_result(
    level: str,
    prep: PreparedLevel,
    pt: dict,
    rep: dict,
    settings: dict,
    censor: CensoringReport,
    options: MetricsOptions,
    pac_lags: np.ndarray,
    L: np.ndarray,
    t0: np.ndarray,
) -> LevelResult:
    """Assemble one level's result.

    Args:
      level: level name.
      prep: the level's sufficient statistics (``prep.K`` lags computed).
      pt: point rates, ``[1, K]`` arrays of
        :func:`~recapa_jax.metrics.estimators.epr.estimate_rates`; rep: the same for
        the resamples, ``[R, K]``.
      settings: JSON-able settings stored in the result.
      censor: the censoring guard's report.
      options: the estimation settings.
      pac_lags: ``[D]`` lags of the PAC slope fit.
      L: ``[E]`` episode lengths; t0: ``[E]`` case times (``-1`` = no case).

    Returns:
      :class:`LevelResult`; requested lags beyond ``prep.K`` (longer than every
      episode) are undefined.
    """
    K = prep.K
    ks = list(options.lags)
    ks_in = [k for k in ks if k <= K]
    windows = list(options.windows)
    eps = options.pac_eps
    conf = options.confidence
    n_cases = prep.n_cases
    notes: list[str] = []
    ci_notes: list[str] = []

    P = {key: v[0] for key, v in _derived(pt, ks_in, windows, pac_lags, eps, K).items()}
    R = _derived(rep, ks_in, windows, pac_lags, eps, K)

    rem = (L - 1 - t0)[t0 >= 0]
    max_rem = int(rem.max()) if rem.size else -1
    n_case_k = pt["n_case"][0]
    n_epr_k = pt["n_epr"][0]
    n_ctrl_k = pt["n_ctrl"][0]
    no_cases = f"no episode has an error at level '{level}' (no cases)"
    pac_rule = pac_support(
        int(n_case_k[0]),
        int(round(pt["n_case_errors"][0][0])),
        options.pac_min_cases,
        options.pac_min_errors,
    )

    def count(arr, k):
        return float(arr[k - 1]) if k <= K else 0.0

    def q_reason(k):
        if n_cases == 0:
            return no_cases
        if k > K or not math.isfinite(P["q"][k - 1]):
            if count(n_case_k, k) == 0:
                return (
                    f"no case observed at lag {k}: every episode with an error ends before "
                    f"t0+{k} (largest remaining horizon {max_rem})"
                )
            return f"q({k}) undefined: IPCW strata with observed cases carry no weight"
        return None

    def p_reason(k):
        if k <= K and math.isfinite(P["p_ctrl"][k - 1]):
            return None
        if settings["estimator"] == "simple":
            return (
                f"no control step at lag {k} (an error-free prefix step t~ with t~+{k} inside "
                "its episode)"
            )
        return (
            f"no case observed at lag {k} has a matching control "
            f"(match_on={list(settings['match_on'])})"
        )

    def epr_reason(k):
        return (
            q_reason(k) or p_reason(k) or (None if math.isfinite(P["epr"][k - 1]) else "undefined")
        )

    def pac_reason(k):
        r = q_reason(k)
        if r:
            return r
        r1 = q_reason(1)
        if r1:
            return f"q(1) undefined: {r1}"
        if pac_rule:
            return pac_rule
        if not math.isfinite(P["pac_ratio"][k - 1]):
            return "q(1) = 0 (no error right after any first error) and pac_eps = 0"
        return None

    def window_reason(fn, name, w):
        bad = [k for k in range(1, w + 1) if fn(k)]
        if bad:
            return f"{name}_k undefined for k={bad}: {fn(bad[0])}"
        return None

    ki = [k - 1 for k in ks_in]

    def per_lag(key, counts, reason, names):
        n = [count(counts, k) for k in ks]
        reasons = [reason(k) for k in ks]
        m = len(ks_in)
        out = _estimates(P[key][ki], R[key][:, ki], n[:m], reasons[:m], conf, ci_notes, names)
        nan = (math.nan, math.nan)
        out += [
            Estimate(math.nan, nan, int(n[j]), reasons[j] or "undefined") for j in range(m, len(ks))
        ]
        return out

    epr_est = per_lag("epr", n_epr_k, epr_reason, [f"EPR_{k}" for k in ks])
    pac_est = per_lag("pac_ratio", n_case_k, pac_reason, [f"PAC_{k}" for k in ks])
    q_est = per_lag("q", n_case_k, q_reason, [f"q({k})" for k in ks])
    p_est = per_lag("p_ctrl", n_ctrl_k, p_reason, [f"p_ctrl({k})" for k in ks])
    nW = np.full(len(windows), n_cases)
    auc_e = _estimates(
        P["auc_epr"],
        R["auc_epr"],
        nW,
        [window_reason(epr_reason, "EPR", w) for w in windows],
        conf,
        ci_notes,
        [f"AUC-EPR_{w}" for w in windows],
    )
    auc_p = _estimates(
        P["auc_pac"],
        R["auc_pac"],
        nW,
        [window_reason(pac_reason, "PAC", w) for w in windows],
        conf,
        ci_notes,
        [f"AUC-PAC_{w}" for w in windows],
    )
    slope_reason = None
    bad = [int(d) for d in pac_lags if q_reason(int(d))]
    if bad:
        slope_reason = f"q(D) undefined for D={bad}: {q_reason(bad[0])}"
    elif pac_rule:
        slope_reason = pac_rule
    elif not math.isfinite(P["pac_slope"]):
        slope_reason = "ln q(D) undefined (q(D) = 0 with pac_eps = 0)"
    (pac_s,) = _estimates(
        np.atleast_1d(P["pac_slope"]),
        np.reshape(R["pac_slope"], (-1, 1)),
        [n_cases],
        [slope_reason],
        conf,
        ci_notes,
        ["PAC slope"],
    )
    er = None
    if len(ks) < 2:
        er = "the EPR slope needs at least two lags"
    else:
        badk = [k for k in ks if epr_reason(k)]
        if badk:
            er = f"EPR_k undefined for k={badk}: {epr_reason(badk[0])}"
    (epr_s,) = _estimates(
        np.atleast_1d(P["epr_slope"]),
        np.reshape(R["epr_slope"], (-1, 1)),
        [n_cases],
        [er],
        conf,
        ci_notes,
        ["EPR slope"],
    )

    if pac_rule and n_cases:
        notes.append(f"PAC_k, AUC-PAC and the PAC slope are not reported: {pac_rule}")
    q1 = P["q"][0]
    if not pac_rule and eps > 0 and math.isfinite(q1) and q1 < eps:
        notes.append(
            f"q(1) = {q1:.3g} < pac_eps = {eps:g}: PAC_k = q(k) / max(q(1), eps) is regularised"
        )
    if not pac_rule and eps > 0 and pac_lags.size and int(pac_lags.max()) <= K:
        qd = P["q"][pac_lags - 1]
        clamped = [
            int(d) for d, v in zip(pac_lags, qd, strict=True) if math.isfinite(v) and v < eps
        ]
        if clamped:
            notes.append(f"PAC slope: ln q(D) floored at ln(pac_eps={eps:g}) for D={clamped}")
    if options.ipcw:
        cov = pt["ipcw_coverage"][0]
        low = [k for k in ks_in if math.isfinite(cov[k - 1]) and cov[k - 1] < 1]
        if low:
            worst = min(cov[k - 1] for k in low)
            notes.append(
                f"IPCW positivity: at lags {low} some strata have no observed case "
                f"(lowest coverage {worst:.1%} of cases); the estimate covers the rest"
            )
    if censor.flagged:
        notes.append(
            f"censoring guard: lags/windows {lag_list(censor.flagged)} are not below the "
            f"{censor.quantile:.0%} quantile of T - t0 ({censor.remaining_horizon_q:g}); "
            f"safe up to {censor.max_safe_lag}"
        )
    if settings["estimator"] == "matched":
        unmatched = [k for k in ks_in if n_case_k[k - 1] > 0 and n_epr_k[k - 1] < n_case_k[k - 1]]
        if unmatched:
            k = unmatched[0]
            notes.append(
                f"matching: at lags {unmatched} some observed cases have no control "
                f"(k={k}: {int(n_epr_k[k - 1])} of {int(n_case_k[k - 1])} matched)"
            )
    notes.extend(dict.fromkeys(ci_notes))

    def masked(reps, ests):
        """Replicates with the columns of undefined numbers set to NaN."""
        out = np.array(reps, dtype=np.float64, copy=True)
        for j, est in enumerate(ests[: out.shape[1]]):
            if not est.defined:
                out[:, j] = np.nan
        return out

    replicates = {
        "epr": masked(R["epr"][:, ki], epr_est),
        "pac_ratio": masked(R["pac_ratio"][:, ki], pac_est),
        "case_rate": masked(R["q"][:, ki], q_est),
        "control_rate": masked(R["p_ctrl"][:, ki], p_est),
        "auc_epr": masked(R["auc_epr"], auc_e),
        "auc_pac": masked(R["auc_pac"], auc_p),
        "pac_slope": masked(np.reshape(R["pac_slope"], (-1, 1)), [pac_s])[:, 0],
        "epr_slope": masked(np.reshape(R["epr_slope"], (-1, 1)), [epr_s])[:, 0],
    }
    diagnostics = {
        "ipcw_coverage": {k: count(pt["ipcw_coverage"][0], k) if k <= K else math.nan for k in ks},
        "matched_case_rate": {k: count(pt["q_matched"][0], k) if k <= K else math.nan for k in ks},
        "n_controls": {k: count(n_ctrl_k, k) for k in ks},
        "n_cases_observed": {k: count(n_case_k, k) for k in ks},
    }
    s = dict(settings)
    s.update({k: v for k, v in prep.info.items() if k.startswith("n_")})
    return LevelResult(
        level=level,
        n_episodes=prep.n_episodes,
        n_cases=n_cases,
        epr=dict(zip(ks, epr_est, strict=True)),
        pac_ratio=dict(zip(ks, pac_est, strict=True)),
        case_rate=dict(zip(ks, q_est, strict=True)),
        control_rate=dict(zip(ks, p_est, strict=True)),
        auc_epr=dict(zip(windows, auc_e, strict=True)),
        auc_pac=dict(zip(windows, auc_p, strict=True)),
        pac_slope=pac_s,
        epr_slope=epr_s,
        settings=s,
        censoring=censor,
        diagnostics=diagnostics,
        notes=notes,
        replicates=replicates,
    )
