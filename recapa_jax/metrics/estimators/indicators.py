"""Step-level error indicators: validation, first-error times, censoring guard.

Conventions used throughout :mod:`recapa_jax.metrics`:

- ``E`` episodes, padded to ``T`` steps. Step indices are 0-based; episode ``i``
  has valid steps ``0 .. L_i - 1`` where ``L_i = lengths[i]``.
- ``errors[i, t]`` is the indicator ``e_t`` of episode ``i`` (``1`` = the step is
  an error). Positions ``t >= L_i`` are padding and are never read.
- The *first-error time* ``t0_i`` is the earliest ``t < L_i`` with ``e_t = 1``
  (``-1`` when the episode has no error; such episodes are no *case*).
- Lag ``k`` after ``t0`` is *observed* iff ``t0 + k < L_i`` (the paper's
  ``t0 + k <= T`` with 1-based steps). The *remaining horizon* of a case is
  ``L_i - 1 - t0_i``: the largest lag it can show.

NumPy only (no JAX), so the metrics run on anyone's logs.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CensoringReport",
    "CensoringWarning",
    "as_error_matrix",
    "censoring_guard",
    "encode_context",
    "first_error_times",
    "pad_ragged",
    "remaining_horizon",
]


# Integer codes spanning fewer values than this are factorised without sorting.
_DENSE_KEYS = 1 << 24


def factorize(values: np.ndarray) -> np.ndarray:
    """Codes ``0 .. n-1`` of a 1-D array in sorted order of the values (like
    ``np.unique(..., return_inverse=True)``, with a sort-free path for small ints)."""
    v = np.asarray(values)
    if v.dtype == bool:
        v = v.astype(np.int64)
    if v.size and np.issubdtype(v.dtype, np.integer):
        lo, hi = int(v.min()), int(v.max())
        if hi - lo < _DENSE_KEYS:
            present = np.zeros(hi - lo + 1, dtype=bool)
            present[v - lo] = True
            rank = np.cumsum(present, dtype=np.int64) - 1
            return rank[v - lo]
    _, inv = np.unique(v, return_inverse=True)
    return inv.reshape(-1).astype(np.int64)


class CensoringWarning(UserWarning):
    """A requested lag or window is not below the 25th percentile of the remaining
    horizon ``T - t0`` (the paper's guard against heavy censoring bias)."""


def pad_ragged(sequences: Sequence[Sequence], fill=0) -> tuple[np.ndarray, np.ndarray]:
    """Pad ``E`` 1-D sequences (sequence ``i`` of length ``L_i``) with ``fill``:
    ``(padded [E, T], lengths [E] int64)`` with ``T = max L_i`` (0 if ``E == 0``)."""
    rows = [np.asarray(s) for s in sequences]
    for i, r in enumerate(rows):
        if r.ndim != 1:
            raise ValueError(
                f"pad_ragged: sequence {i} has shape {r.shape}; expected a 1-D sequence of steps"
            )
    lengths = np.array([r.shape[0] for r in rows], dtype=np.int64)
    T = int(lengths.max()) if len(rows) else 0
    dtype = np.result_type(*[r.dtype for r in rows]) if rows else np.float64
    out = np.full((len(rows), T), fill, dtype=dtype)
    for i, r in enumerate(rows):
        out[i, : r.shape[0]] = r
    return out, lengths


def _as_2d(errors, name: str) -> np.ndarray:
    if isinstance(errors, (list, tuple)):
        try:
            arr = np.asarray(errors)
        except ValueError as exc:  # inhomogeneous lengths
            raise ValueError(
                f"{name} is ragged (episodes of different lengths) and no lengths were given: "
                "pass a padded [E, T] array with lengths= or mask=, or use pad_ragged(sequences)"
            ) from exc
    else:
        arr = np.asarray(errors)
    if arr.dtype == object:
        raise ValueError(
            f"{name} has dtype object (ragged or mixed values); expected a padded [E, T] array of "
            "0/1 with lengths= or mask= (see pad_ragged for lists of episodes)"
        )
    if arr.ndim != 2:
        raise ValueError(
            f"{name} has shape {arr.shape}; expected [E, T] (episodes x steps); "
            "for a single episode pass errors[None]"
        )
    return arr


def as_error_matrix(
    errors, lengths=None, mask=None, *, name: str = "errors"
) -> tuple[np.ndarray, np.ndarray]:
    """Validate step-level error indicators: ``(e [E, T] bool, lengths [E] int64)``,
    ``e`` False on padding.

    Args:
      errors: ``[E, T]`` array-like of 0/1 (bool, int or float). Entries at padded
        positions (``t >= lengths[i]``) are ignored and may hold anything (NaN too).
      lengths: ``[E]`` ints in ``[0, T]`` (None with ``mask=None``: all ``T`` steps).
      mask: ``[E, T]`` bool, True on valid steps; every row must be a prefix.
      name: how to call the array in error messages.

    Raises:
      ValueError: ragged input, wrong shapes, lengths out of range, a mask with
        holes, or a non-binary value at a valid step (episode, step and value named).
    """
    arr = _as_2d(errors, name)
    E, T = arr.shape
    L = _valid_lengths(lengths, mask, E, T, name)
    valid = np.arange(T)[None, :] < L[:, None]
    if arr.dtype == bool:
        return arr & valid, L
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be numeric or boolean 0/1; got dtype {arr.dtype}")
    vals = np.where(valid, arr, 0)
    bad = valid & ~((vals == 0) | (vals == 1))
    if bad.any():
        i, t = (int(v[0]) for v in np.nonzero(bad))
        raise ValueError(
            f"{name}[{i}, {t}] = {arr[i, t].item()!r} is not binary; "
            "error indicators must be 0 or 1"
        )
    return vals.astype(bool), L


def _valid_lengths(lengths, mask, E: int, T: int, name: str) -> np.ndarray:
    """``[E]`` int64 valid steps per episode from ``lengths`` or a prefix ``mask``."""
    if lengths is not None and mask is not None:
        raise ValueError("give lengths= or mask=, not both")
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (E, T):
            raise ValueError(f"mask has shape {m.shape}; expected {(E, T)} like {name}")
        if m.dtype != bool:
            if not np.isin(m, (0, 1)).all():
                raise ValueError("mask must be boolean (or 0/1)")
            m = m.astype(bool)
        L = m.sum(axis=1).astype(np.int64)
        bad = np.flatnonzero(((np.arange(T)[None, :] < L[:, None]) != m).any(axis=1))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"mask row {i} is not a prefix (valid steps must be 0..L-1 with no holes): "
                f"{m[i].astype(int).tolist()[:20]}"
            )
        return L
    if lengths is None:
        return np.full(E, T, dtype=np.int64)
    L = np.asarray(lengths)
    if L.shape != (E,):
        raise ValueError(f"lengths has shape {L.shape}; expected ({E},), one per episode")
    integral = np.issubdtype(L.dtype, np.integer) or (
        np.issubdtype(L.dtype, np.floating) and np.all(np.isfinite(L) & (L == np.round(L)))
    )
    if not integral:
        raise ValueError(f"lengths must be integers; got dtype {L.dtype}")
    L = L.astype(np.int64)
    if L.size and (L.min() < 0 or L.max() > T):
        i = int(np.flatnonzero((L < 0) | (L > T))[0])
        raise ValueError(f"lengths[{i}] = {int(L[i])} is outside [0, {T}] (T = errors.shape[1])")
    return L


def first_error_times(errors, lengths=None, mask=None) -> np.ndarray:
    """``t0 [E] int64``: each episode's earliest step with an error (``-1``: none);
    the arguments are :func:`as_error_matrix`'s."""
    e, _ = as_error_matrix(errors, lengths, mask)
    return _first_error_times(e)


def _first_error_times(e: np.ndarray) -> np.ndarray:
    has = e.any(axis=1)
    return np.where(has, e.argmax(axis=1), -1).astype(np.int64)


def remaining_horizon(t0, lengths) -> np.ndarray:
    """Largest observable lag after the first error ``t0 [E]``: ``L - 1 - t0``, ``[E]``
    int64 (``-1`` where ``t0 == -1``, no case)."""
    t0 = np.asarray(t0, dtype=np.int64)
    L = np.asarray(lengths, dtype=np.int64)
    return np.where(t0 >= 0, L - 1 - t0, -1)


@dataclass(frozen=True)
class CensoringReport:
    """The censoring guard of Appendix E ("restrict W below the 25th percentile of
    the remaining horizon T - t0").

    Attributes:
      quantile: the quantile used (0.25 in the paper).
      remaining_horizon_q: that quantile of ``L - 1 - t0`` over cases (NaN: no case).
      max_safe_lag: the largest integer lag strictly below it (0 if none).
      flagged: requested lags / windows that are not strictly below it.
    """

    quantile: float
    remaining_horizon_q: float
    max_safe_lag: int
    flagged: tuple[int, ...]

    def to_dict(self) -> dict:
        q = self.remaining_horizon_q
        return {
            "quantile": self.quantile,
            "remaining_horizon_quantile": None if not np.isfinite(q) else float(q),
            "max_safe_lag": int(self.max_safe_lag),
            "flagged": [int(k) for k in self.flagged],
        }


def censoring_guard(
    t0, lengths, lags: Sequence[int], *, quantile: float = 0.25, warn: bool = True, label: str = ""
) -> CensoringReport:
    """Check lags ``k`` and windows ``W`` against the ``quantile`` (0.25 in the paper)
    of the remaining horizon of the cases ``t0 [E]`` (``-1`` = no case); ``warn``:
    emit a :class:`CensoringWarning` naming the flagged ones, prefixed by ``label``."""
    r = remaining_horizon(t0, lengths)[np.asarray(t0) >= 0]
    if r.size == 0:
        return CensoringReport(quantile, float("nan"), 0, ())
    q = float(np.quantile(r, quantile))
    max_safe = int(np.ceil(q) - 1) if q > 0 else 0
    flagged = tuple(sorted({int(k) for k in lags if k >= q}))
    if flagged and warn:
        prefix = f"[{label}] " if label else ""
        warnings.warn(
            f"{prefix}lags/windows {lag_list(flagged)} are not below the {quantile:.0%} quantile "
            f"of the remaining horizon T - t0 ({q:g} steps over {r.size} cases): heavy censoring; "
            f"lags up to {max_safe} are safe",
            CensoringWarning,
            stacklevel=3,
        )
    return CensoringReport(quantile, q, max_safe, flagged)


def lag_list(lags) -> str:
    """``[1, 2, 3, 7, 9, 10]`` -> ``"[1-3, 7, 9-10]"`` (short messages for many lags)."""
    steps = enumerate(sorted(int(k) for k in lags))  # a run keeps k - position constant
    runs = [[k for _, k in run] for _, run in itertools.groupby(steps, lambda p: p[1] - p[0])]
    return "[" + ", ".join(f"{r[0]}" if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs) + "]"


def encode_context(values, lengths, T: int, *, name: str, bins=None) -> np.ndarray:
    """Encode a context column, ``[E]`` (per episode) or ``[E, T]`` (per step) labels,
    as ``codes [E, T] int64`` in ``0 .. n_values - 1`` on valid steps, ``-1`` on padding.

    ``bins``: optional increasing edges; numeric values are replaced by
    ``np.digitize(values, bins)`` before encoding (a horizon bin, say). ``name`` names
    the column in error messages.
    """
    codes = encode_context_compact(values, lengths, T, name=name, bins=bins)
    L = np.asarray(lengths, dtype=np.int64)
    valid = np.arange(T)[None, :] < L[:, None]
    grid = codes[:, None] if codes.ndim == 1 else codes
    return np.where(valid, grid, -1).astype(np.int64)


def encode_context_compact(values, lengths, T: int, *, name: str, bins=None) -> np.ndarray:
    """Like :func:`encode_context` but keeps per-episode input per episode.

    Returns:
      ``[E]`` codes for ``[E]`` input (every episode counts, even an empty one),
      ``[E, T]`` codes for ``[E, T]`` input: ``>= 0`` on valid steps (``-1`` or an
      unused code on padding).
    """
    L = np.asarray(lengths, dtype=np.int64)
    E = L.shape[0]
    v = np.asarray(values)
    if v.dtype == object:
        try:
            v = v.astype(str)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"context '{name}' has values that are not labels") from exc
    if v.shape == (E,):
        vals, valid = v, None
    elif (
        v.shape == (E, T)
        and bins is None
        and np.issubdtype(v.dtype, np.integer)
        and v.size
        and (int(v.max()) - int(v.min()) < _DENSE_KEYS)
    ):
        # fast path for small integer ids: shifted to start at 0, not compacted (unused
        # codes are harmless: codes are only compared for equality on valid steps)
        lo = int(v.min())
        return v if lo == 0 else np.subtract(v, lo, dtype=np.promote_types(v.dtype, np.int32))
    elif v.shape == (E, T):
        valid = np.arange(T)[None, :] < L[:, None]
        vals = v[valid]
    else:
        raise ValueError(f"context '{name}' has shape {v.shape}; expected ({E},) or ({E}, {T})")
    if bins is not None:
        if not np.issubdtype(vals.dtype, np.number):
            raise ValueError(f"context '{name}' must be numeric to be binned; got {vals.dtype}")
        edges = np.asarray(bins, dtype=np.float64)
        if edges.ndim != 1 or np.any(np.diff(edges) <= 0):
            raise ValueError(f"bins for '{name}' must be strictly increasing; got {bins!r}")
        vals = np.digitize(vals, edges)
    if np.issubdtype(vals.dtype, np.floating) and not np.all(np.isfinite(vals)):
        raise ValueError(f"context '{name}' has NaN/inf at a valid step")
    inv = factorize(vals.reshape(-1)) if vals.size else np.zeros(0, dtype=np.int64)
    if valid is None:
        return inv
    codes = np.full((E, T), -1, dtype=np.int64)
    codes[valid] = inv
    return codes
