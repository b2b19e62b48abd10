"""Vectorised, seeded bootstrap over episodes.

A resample draws ``E`` episode indices with replacement; it is represented by
its weight vector ``w [E]`` (how often each episode was drawn). Every estimator
in this package is a function of weighted sums of per-episode sufficient
statistics, so a block of ``r`` resamples is one ``[r, E] @ [E, C]`` product
(BLAS) instead of ``r`` passes over the data.

The weights depend only on ``(seed, n_episodes, n_resamples)``; the block size
is a fixed function of ``n_episodes``, so results never depend on memory or
timing.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

__all__ = ["bootstrap_weights", "paired_difference_ci", "percentile_ci", "rate_ci"]

# Target size of one [r, E] float32 weight block (elements).
_BLOCK_ELEMENTS = 4_000_000


def block_size(n_episodes: int) -> int:
    """Resamples per block for ``n_episodes`` episodes (a pure function of it)."""
    return int(max(1, min(256, _BLOCK_ELEMENTS // max(1, n_episodes))))


def bootstrap_weights(
    n_episodes: int, n_resamples: int, seed: int = 0, dtype=np.float32, strata=None
) -> Iterator[np.ndarray]:
    """Yield blocks ``w [r, E]`` of ``n_resamples`` resamples of ``E = n_episodes`` in all,
    drawn by ``numpy.random.default_rng(seed)``: row ``b`` counts how often each episode
    was drawn in that resample (rows sum to ``E``, and to ``n_s`` within each stratum).

    ``dtype``: float (exact up to 2**24 in float32) or an unsigned integer type (uint8: a
    quarter of the memory traffic; a count that does not fit raises, which for uint8 needs
    an episode drawn 256 times). ``strata``: optional ``[E]`` labels (e.g. the seed of each
    episode): a resample then draws ``n_s`` episodes with replacement from each stratum of
    ``n_s`` episodes, so every stratum keeps its size (a stratified bootstrap).
    """
    if n_episodes < 0 or n_resamples < 0:
        raise ValueError(f"n_episodes={n_episodes} and n_resamples={n_resamples} must be >= 0")
    rng = np.random.default_rng(seed)
    r_max = block_size(n_episodes)
    slot_lo = slot_n = members = None
    if strata is not None:
        labels = np.asarray(strata)
        if labels.shape != (n_episodes,):
            raise ValueError(f"strata has shape {labels.shape}; expected ({n_episodes},)")
        _, code = np.unique(labels, return_inverse=True)
        members = np.argsort(code.reshape(-1), kind="stable")
        counts = np.bincount(code.reshape(-1))
        starts = np.r_[0, np.cumsum(counts)[:-1]]  # slot j draws from its stratum's members
        slot_lo, slot_n = np.repeat(starts, counts), np.repeat(counts, counts)
    done = 0
    while done < n_resamples:
        r = min(r_max, n_resamples - done)
        if members is None:
            idx = rng.integers(0, max(n_episodes, 1), size=(r, n_episodes), dtype=np.int64)
        else:
            idx = members[slot_lo + rng.integers(0, slot_n, size=(r, n_episodes), dtype=np.int64)]
        w = np.empty((r, n_episodes), dtype=dtype)
        top = 0
        for b in range(r):  # row-wise bincount: cache friendly, faster than one flat call
            c = np.bincount(idx[b], minlength=n_episodes)
            top = max(top, int(c.max(initial=0)))
            w[b] = c
        if np.issubdtype(np.dtype(dtype), np.integer) and top > np.iinfo(dtype).max:
            raise ValueError(f"a bootstrap count of {top} does not fit {np.dtype(dtype)}")
        done += r
        yield w


def percentile_ci(
    replicates: np.ndarray, confidence: float = 0.95, min_finite: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Percentile bootstrap interval along axis 0 of ``replicates [R, ...]`` (NaN =
    undefined in that resample): ``(lo [...], hi [...], finite_fraction [...])``, NaN
    where fewer than ``min_finite`` of the replicates are finite."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence}")
    rep = np.asarray(replicates, dtype=np.float64)
    shape = rep.shape[1:]
    if rep.shape[0] == 0:
        nan = np.full(shape, np.nan)
        return nan, nan.copy(), np.zeros(shape)
    finite = np.isfinite(rep)
    frac = finite.mean(axis=0)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.full(shape, np.nan), np.full(shape, np.nan)
    ok = (frac >= min_finite).reshape(-1)
    if ok.any():
        flat = np.where(finite, rep, np.nan).reshape(rep.shape[0], -1)[:, ok]
        lo.reshape(-1)[ok], hi.reshape(-1)[ok] = np.nanquantile(flat, [alpha, 1 - alpha], axis=0)
    return lo, hi, frac


def rate_ci(x, rng: np.random.Generator, n_resamples: int = 1000) -> dict:
    """A rate (the mean of ``x [n]``, e.g. 0/1 successes) with its 95% percentile
    bootstrap interval: ``n_resamples`` resamples of ``n`` draws with replacement from
    ``rng`` (which advances, so successive calls draw independent resamples).

    Returns:
      ``{"value", "ci": [lo, hi], "n"}`` (JSON-able); ``None`` values when ``x`` is empty.
    """
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {"value": None, "ci": [None, None], "n": 0}
    boots = x[rng.integers(0, x.size, size=(n_resamples, x.size))].mean(1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return {"value": float(x.mean()), "ci": [float(lo), float(hi)], "n": int(x.size)}


def paired_difference_ci(a, b, n_resamples: int, seed: int = 0) -> dict:
    """Mean of ``b - a`` over the same tasks (``a, b [n]``, e.g. 0/1 successes of two
    conditions) with its 95% percentile interval over the :func:`bootstrap_weights`
    resamples of the tasks, and the fraction of resamples above 0.

    Returns:
      ``{"value", "n", "ci": [lo, hi], "p_above_zero"}`` (JSON-able); ``ci`` is
      ``[None, None]``, without ``p_above_zero``, for no resample or fewer than two tasks.
    """
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    out = {"value": float(d.mean()), "n": int(d.size), "ci": [None, None]}
    if n_resamples and d.size > 1:
        weights = bootstrap_weights(d.size, n_resamples, seed, dtype=np.float64)
        boots = np.concatenate([w @ d for w in weights]) / d.size
        lo, hi = np.percentile(boots, [2.5, 97.5])  # percentile_ci differs in the last bit
        out["ci"] = [float(lo), float(hi)]
        out["p_above_zero"] = float((boots > 0).mean())
    return out
