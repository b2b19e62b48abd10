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

All functions take ``[..., K]`` arrays whose last axis is lag ``k = 1..K``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["auc_epr", "auc_pac", "least_squares_slope", "pac_ratio", "pac_slope"]


def pac_ratio(q: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """``PAC_k = q(k) / max(q(1), eps)``.

    Args:
      q: ``[..., K]`` case probabilities at lags ``1..K``.
      eps: floor of the denominator (0 = none: ``q(1) = 0`` gives NaN).

    Returns:
      ``[..., K]`` (``PAC_1 = 1`` whenever ``q(1) >= eps``).
    """
    q = np.asarray(q, dtype=np.float64)
    q1 = q[..., :1]
    den = np.maximum(q1, eps) if eps > 0 else q1
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, q / np.where(den > 0, den, 1.0), np.nan)


def least_squares_slope(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Slope of the least-squares line of ``y`` on ``x`` along the last axis.

    Args:
      x: ``[D]`` abscissae (at least two distinct values).
      y: ``[..., D]``; any NaN in a row makes that row's slope NaN.

    Returns:
      ``[...]`` slopes.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.size < 2 or np.ptp(x) == 0:
        raise ValueError(f"a slope needs at least two distinct abscissae; got {x.tolist()}")
    xc = x - x.mean()
    y = np.asarray(y, dtype=np.float64)
    return ((y - y.mean(axis=-1, keepdims=True)) * xc).sum(axis=-1) / (xc**2).sum()


def pac_slope(q: np.ndarray, lags: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Scalar PAC of Section 3.5: ``-slope(D, ln q(D))`` over ``D`` in ``lags``.

    Args:
      q: ``[..., K]`` case probabilities at lags ``1..K``.
      lags: ``[D]`` lags of the fit (1-based, each ``<= K``).
      eps: ``ln max(q, eps)``; 0 = no floor (a zero gives NaN).

    Returns:
      ``[...]``.
    """
    q = np.asarray(q, dtype=np.float64)
    lags = np.asarray(lags, dtype=np.int64)
    qd = q[..., lags - 1]
    qd = np.maximum(qd, eps) if eps > 0 else qd
    with np.errstate(divide="ignore", invalid="ignore"):
        lq = np.where(qd > 0, np.log(np.where(qd > 0, qd, 1.0)), np.nan)
    lq = np.where(np.isnan(qd), np.nan, lq)
    return -least_squares_slope(lags, lq)


def auc_epr(epr: np.ndarray, window: int) -> np.ndarray:
    """``AUC-EPR_W = sum_{k=1..W} EPR_k`` (a sum, as in Appendix E).

    Args:
      epr: ``[..., K]`` with ``K >= window``.
      window: ``W``.

    Returns:
      ``[...]`` (NaN if any ``EPR_k`` in the window is NaN).
    """
    return np.asarray(epr, dtype=np.float64)[..., :window].sum(axis=-1)


def auc_pac(pac: np.ndarray, window: int) -> np.ndarray:
    """``AUC-PAC_W = (1/W) sum_{k=1..W} PAC_k`` (a mean, as in Appendix E).

    Args:
      pac: ``[..., K]`` with ``K >= window``.
      window: ``W``.

    Returns:
      ``[...]``.
    """
    return np.asarray(pac, dtype=np.float64)[..., :window].mean(axis=-1)
