"""PAC and the one-number summaries, vectorised over bootstrap replicates.

Two PAC definitions are in the paper; both are computed:

- Section 3.5 (scalar): ``PAC = -slope(D, ln q(D))``, the least-squares slope of
  the log post-error risk ``q(D) = P(e_{t0+D} = 1 | e_{t0} = 1)`` over a fixed
  range of lags ``D`` (larger = faster recovery; ``q(D) = q(1) exp(-PAC (D-1))``
  for an exponential decay).
- Appendix E (curve): ``PAC_k = q(k) / q(1)`` and ``AUC-PAC_W = mean_{k<=W} PAC_k``.

``eps`` regularisation ("if q(1) is very small, ... regularize with a small
epsilon"): the ratio uses ``max(q(1), eps)`` as denominator and the log fit uses
``ln max(q(D), eps)``; with ``eps = 0`` a zero gives NaN instead.

*When PAC is reported* (:func:`pac_support`): with few first-error cases, or few
errors at ``t0 + 1``, ``q(1)`` is near 0 or barely estimated and ``q(k) / q(1)``
explodes. PAC_k, AUC-PAC_W and the PAC slope are reported only when at least
``min_cases`` first-error cases are observed at lag 1 and ``min_errors`` of them have
an error at ``t0 + 1`` (defaults 20 and 5: with 5 events the relative standard error
of ``q(1)`` is at most about ``1 / sqrt(5) = 0.45``, the usual rule for a ratio's
denominator; a percentile bootstrap over fewer than about 20 cases has too few
distinct resamples); otherwise they are undefined, with the reason. A defined
value's CI is the percentile interval of ``q*(k) / q*(1)`` over the rates' resamples.

All functions take ``[..., K]`` arrays whose last axis is lag ``k = 1..K``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "PAC_MIN_CASES",
    "PAC_MIN_ERRORS",
    "auc_epr",
    "auc_pac",
    "least_squares_slope",
    "pac_ratio",
    "pac_slope",
    "pac_support",
]

PAC_MIN_CASES = 20
PAC_MIN_ERRORS = 5


def pac_support(
    n_lag1: int,
    n_lag1_errors: int,
    min_cases: int = PAC_MIN_CASES,
    min_errors: int = PAC_MIN_ERRORS,
) -> str | None:
    """None when PAC can be reported by the rule in the module docstring, else why not.

    ``n_lag1`` first-error cases are observed at lag 1 (``t0 + 1`` inside the episode),
    ``n_lag1_errors`` of them with an error at ``t0 + 1`` (the count behind ``q(1)``).
    """
    if n_lag1 < min_cases:
        return (
            f"too few first-error cases for PAC: {int(n_lag1)} observed at lag 1 "
            f"(< pac_min_cases={min_cases})"
        )
    if n_lag1_errors < min_errors:
        return (
            f"q(1) has too little support for PAC = q(k) / q(1): {int(n_lag1_errors)} of "
            f"{int(n_lag1)} cases have an error at t0+1 (< pac_min_errors={min_errors})"
        )
    return None


def pac_ratio(q: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """``PAC_k = q(k) / max(q(1), eps)``, ``[..., K]`` (``eps = 0``: ``q(1) = 0`` gives NaN)."""
    q = np.asarray(q, dtype=np.float64)
    q1 = q[..., :1]
    den = np.maximum(q1, eps) if eps > 0 else q1
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, q / np.where(den > 0, den, 1.0), np.nan)


def least_squares_slope(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Slopes ``[...]`` of the least-squares lines of ``y [..., D]`` on ``x [D]`` (at least
    two distinct values); a NaN in a row of ``y`` makes its slope NaN."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.size < 2 or np.ptp(x) == 0:
        raise ValueError(f"a slope needs at least two distinct abscissae; got {x.tolist()}")
    xc = x - x.mean()
    y = np.asarray(y, dtype=np.float64)
    return ((y - y.mean(axis=-1, keepdims=True)) * xc).sum(axis=-1) / (xc**2).sum()


def pac_slope(q: np.ndarray, lags: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Scalar PAC of Section 3.5, ``[...]``: ``-slope(D, ln max(q(D), eps))`` over the
    1-based ``lags [D]`` (each ``<= K``); ``eps = 0``: no floor (a zero gives NaN)."""
    q = np.asarray(q, dtype=np.float64)
    lags = np.asarray(lags, dtype=np.int64)
    qd = q[..., lags - 1]
    qd = np.maximum(qd, eps) if eps > 0 else qd
    # the log only sees positive values (NaN, 0 and below give NaN): no warning to silence
    lq = np.where(qd > 0, np.log(np.where(qd > 0, qd, 1.0)), np.nan)
    return -least_squares_slope(lags, lq)


def auc_epr(epr: np.ndarray, window: int) -> np.ndarray:
    """``AUC-EPR_W = sum_{k=1..W} EPR_k`` (a sum, as in Appendix E) of ``epr [..., K]``,
    ``K >= W``: ``[...]`` (NaN if any ``EPR_k`` in the window is NaN)."""
    return np.asarray(epr, dtype=np.float64)[..., :window].sum(axis=-1)


def auc_pac(pac: np.ndarray, window: int) -> np.ndarray:
    """``AUC-PAC_W = (1/W) sum_{k=1..W} PAC_k`` (a mean, as in Appendix E) of
    ``pac [..., K]``, ``K >= W``: ``[...]``."""
    return np.asarray(pac, dtype=np.float64)[..., :window].mean(axis=-1)
