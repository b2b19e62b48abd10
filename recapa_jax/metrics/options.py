"""Estimation settings of the EPR / PAC metrics: :class:`MetricsOptions`.

One frozen dataclass holds every setting of :func:`~recapa_jax.metrics.metrics_from_arrays`,
validated when built: a bad value fails before any data is read, naming the option.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .estimators.epr import CONTEXT_KEYS, MATCH_KEYS, STRATA_KEYS
from .estimators.pac import PAC_MIN_CASES, PAC_MIN_ERRORS

__all__ = [
    "CONTEXT_KEYS",
    "OptionError",
    "DEFAULT_WINDOWS",
    "ESTIMATORS",
    "MATCH_KEYS",
    "STRATA_KEYS",
    "MetricsOptions",
    "parse_lags",
]

DEFAULT_WINDOWS = (3, 5)
ESTIMATORS = ("auto", "simple", "matched")
_ALIASES = {"family": "category", "subgoal_id": "subgoal"}
INT_FIELDS = {  # integer setting -> its smallest value
    **dict.fromkeys(("n_neighbors", "time_bin_width", "ipcw_t0_bins", "max_latent_pairs"), 1),
    **dict.fromkeys(("n_resamples", "seed", "pac_min_cases", "pac_min_errors"), 0),
}


class OptionError(ValueError):
    """A setting is invalid, or asks for context that the data does not have."""


def parse_lags(k) -> tuple[int, ...]:
    """Sorted unique positive lags from an int ``N`` (lags ``1..N``), an iterable of ints,
    or a string ``"N"`` (``1..N``), ``"A..B"`` / ``"A-B"`` / ``"A:B"`` (``A..B``) or
    ``"1,2,5"``; :class:`OptionError` for anything else or a lag below 1."""
    if isinstance(k, str):
        text = k.strip()
        try:
            for sep in ("..", ":", "-"):  # a leading "-" is a sign, not a range
                if sep in text.lstrip("-"):
                    a, b = text.split(sep, 1)
                    return parse_lags(range(int(a), int(b) + 1))
            if "," in text:
                return parse_lags([int(x) for x in text.split(",") if x.strip()])
            return parse_lags(int(text))
        except ValueError as exc:
            if isinstance(exc, OptionError):
                raise
            raise OptionError(
                f"cannot read lags from {k!r}; expected N (1..N), A..B, A-B or a comma list"
            ) from exc
    if isinstance(k, (int, np.integer)) and not isinstance(k, bool):
        if k < 1:
            raise OptionError(f"the largest lag must be >= 1; got k={k}")
        return tuple(range(1, int(k) + 1))
    if isinstance(k, Iterable):
        out = []
        for x in k:
            if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
                raise OptionError(f"lags must be positive integers; got {x!r}")
            out.append(int(x))
        if not out:
            raise OptionError("no lag requested (empty list)")
        return tuple(sorted(set(out)))
    raise OptionError(f"lags must be an int, an iterable of ints or a range string; got {k!r}")


def _keys(value, name: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """A comma / plus separated string or an iterable of key names, aliases resolved."""
    if isinstance(value, str):
        value = [x for x in value.replace("+", ",").split(",") if x.strip()]
    try:
        items = [str(x).strip() for x in value]
    except TypeError:
        raise OptionError(f"{name} must be a list of keys; got {value!r}") from None
    out = tuple(_ALIASES.get(x, x) for x in items)
    for key in out:
        if key not in allowed:
            raise OptionError(f"unknown {name} key {key!r}; expected some of {allowed}")
    return tuple(dict.fromkeys(out))


def _int(value, name: str, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise OptionError(f"{name} must be an integer; got {value!r}")
    if value < lo:
        raise OptionError(f"{name} must be >= {lo}; got {value}")
    return int(value)


def _number(value, name: str, ok, bound: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
        raise OptionError(f"{name} must be a number {bound}; got {value!r}")
    if not ok(float(value)):
        raise OptionError(f"{name} must be {bound}; got {value}")
    return float(value)


def parse_windows(w) -> tuple[int, ...]:
    """Window sizes: a list or tuple, an int or a comma string (None or empty: none)."""
    if w is None or (isinstance(w, (tuple, list)) and not w):
        return ()
    try:
        if isinstance(w, str):
            w = [int(x) for x in w.split(",") if x.strip()]
        elif isinstance(w, (int, np.integer)) and not isinstance(w, bool):
            w = [w]
        return parse_lags(list(w))
    except (TypeError, ValueError) as exc:
        raise OptionError(f"windows: {exc}") from None


def _horizon_bins(bins) -> tuple[float, ...]:
    try:
        edges = tuple(float(b) for b in bins)
    except (TypeError, ValueError):
        raise OptionError(f"horizon_bins must be increasing numbers; got {bins!r}") from None
    if not edges or any(b <= a for a, b in zip(edges, edges[1:], strict=False)):
        raise OptionError(f"horizon_bins must be strictly increasing; got {list(edges)}")
    if not all(math.isfinite(b) for b in edges):
        raise OptionError(f"horizon_bins must be finite; got {list(edges)}")
    return edges


def _pac_range(r) -> tuple[int, int]:
    """``(lo, hi)`` lags with ``1 <= lo < hi`` from a pair or an ``"A..B"`` string."""
    if isinstance(r, str):  # "A..B" (the command line)
        try:
            lags = parse_lags(r)
        except OptionError:
            lags = ()
        if len(lags) < 2:
            raise OptionError(f"pac_range must be (lo, hi) or 'A..B'; got {r!r}")
        r = (lags[0], lags[-1])
    try:
        lo, hi = (int(x) for x in r)
    except (TypeError, ValueError):
        raise OptionError(f"pac_range must be (lo, hi) lags; got {r!r}") from None
    if lo < 1 or hi <= lo:
        raise OptionError(f"pac_range must be (lo, hi) with 1 <= lo < hi; got {r}")
    return lo, hi


@dataclass(frozen=True)
class MetricsOptions:
    """Settings of the EPR / PAC estimation (frozen; validated on construction).

    Attributes:
      k: lags to report: int ``N`` (``1..N``), an iterable of ints, or ``"A..B"``;
        stored as a sorted tuple (see :attr:`lags`).
      windows: ``W`` of AUC-EPR_W / AUC-PAC_W (default 3, 5); ``()`` = none.
      estimator: ``"simple"`` (main text: pooled error-free controls), ``"matched"``
        (Appendix E: case-control matching on context) or ``"auto"`` (matched when
        any context is given).
      match_on: matching keys, some of ``subgoal, horizon, category, time, latent``
        (``family`` / ``subgoal_id`` are accepted aliases); None = every context
        given; ``()`` = one cell of all controls.
      exclude_own_episode: matched controls from other episodes only.
      n_neighbors, metric: latent matching (``"euclidean"`` or ``"cosine"``).
      time_bin_width: steps per bin of the ``time`` matching key.
      horizon_bins: increasing bin edges for the ``horizon`` context (None = raw values).
      max_latent_pairs: guard on the size of one cell's latent distance matrix.
      ipcw: inverse-probability-of-censoring weighting of the cases.
      ipcw_strata: keys of ``t0, subgoal, horizon, category``; ``"auto"`` = ``t0``
        plus category and horizon when given.
      ipcw_t0_bins: quantile bins of ``t0`` for the ``t0`` stratum.
      pac_range: ``(lo, hi)`` lags of the PAC slope fit (default ``(1, max(2, max k))``);
        a string ``"A..B"`` is read with :func:`parse_lags`.
      pac_eps: floor of ``q(1)`` in ``PAC_k = q(k) / max(q(1), eps)`` and of ``q(D)`` in
        ``ln q(D)`` (0 = none: a zero gives an undefined value).
      pac_min_cases, pac_min_errors: PAC needs this many first-error cases observed at
        lag 1, and this many of them with an error at ``t0 + 1``
        (:func:`~recapa_jax.metrics.pac_support`; both 0 = no rule).
      n_resamples, seed, confidence: episode bootstrap (0 resamples = no CIs).
      censoring_quantile: quantile of the remaining horizon ``T - t0`` below which lags
        and windows should stay (0.25 in the paper).
      warn: emit :class:`~recapa_jax.metrics.CensoringWarning` when a lag or window is
        not below it.

    Raises:
      OptionError: (a ``ValueError``) naming the option and the bad value.
    """

    k: tuple[int, ...] | int | str = 10
    windows: tuple[int, ...] = DEFAULT_WINDOWS
    estimator: str = "auto"
    match_on: tuple[str, ...] | str | None = None
    exclude_own_episode: bool = False
    n_neighbors: int = 1
    metric: str = "euclidean"
    time_bin_width: int = 10
    horizon_bins: tuple[float, ...] | None = None
    max_latent_pairs: int = 20_000_000
    ipcw: bool = True
    ipcw_strata: tuple[str, ...] | str = "auto"
    ipcw_t0_bins: int = 4
    pac_range: tuple[int, int] | str | None = None
    pac_eps: float = 1e-3
    pac_min_cases: int = PAC_MIN_CASES
    pac_min_errors: int = PAC_MIN_ERRORS
    n_resamples: int = 1000
    seed: int = 0
    confidence: float = 0.95
    censoring_quantile: float = 0.25
    warn: bool = True

    def __post_init__(self):
        put = lambda name, v: object.__setattr__(self, name, v)
        try:
            put("k", parse_lags(self.k))
        except ValueError as exc:
            raise OptionError(f"k: {exc}") from None
        put("windows", parse_windows(self.windows))
        if self.estimator not in ESTIMATORS:
            raise OptionError(f"estimator must be one of {ESTIMATORS}; got {self.estimator!r}")
        if self.match_on is not None:
            put("match_on", _keys(self.match_on, "matching", MATCH_KEYS))
            if self.estimator == "simple" and self.match_on:
                raise OptionError(
                    f"match_on={self.match_on} applies to estimator='matched' only "
                    "(estimator='simple')"
                )
        if not (isinstance(self.ipcw_strata, str) and self.ipcw_strata == "auto"):
            put("ipcw_strata", _keys(self.ipcw_strata, "IPCW stratum", STRATA_KEYS))
        for name in ("exclude_own_episode", "ipcw", "warn"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise OptionError(f"{name} must be True or False; got {getattr(self, name)!r}")
            put(name, bool(getattr(self, name)))
        for name, lo in INT_FIELDS.items():
            put(name, _int(getattr(self, name), name, lo))
        if self.metric not in ("euclidean", "cosine"):
            raise OptionError(f"metric must be 'euclidean' or 'cosine'; got {self.metric!r}")
        if self.horizon_bins is not None:
            put("horizon_bins", _horizon_bins(self.horizon_bins))
        if self.pac_range is not None:
            put("pac_range", _pac_range(self.pac_range))
        for name in ("confidence", "censoring_quantile"):
            put(name, _number(getattr(self, name), name, lambda v: 0.0 < v < 1.0, "in (0, 1)"))
        nonnegative = lambda v: math.isfinite(v) and v >= 0
        put("pac_eps", _number(self.pac_eps, "pac_eps", nonnegative, ">= 0"))

    # ------------------------------------------------------------------ helpers
    @property
    def lags(self) -> tuple[int, ...]:
        """The requested lags, sorted (``k`` after normalisation)."""
        return self.k

    @property
    def slope_range(self) -> tuple[int, int]:
        """``pac_range`` or its default ``(1, max(2, max k))``."""
        return self.pac_range or (1, max(2, max(self.k)))

    @property
    def max_lag(self) -> int:
        """The largest lag any number needs (lags, windows and the PAC slope range)."""
        return max(max(self.k), max(self.windows, default=1), self.slope_range[1])

    def replace(self, **changes) -> MetricsOptions:
        """A copy with some settings changed (validated again)."""
        bad = [k for k in changes if k not in _FIELDS]
        if bad:
            raise TypeError(f"unknown metrics option(s) {bad}; expected some of {list(_FIELDS)}")
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_kwargs(cls, base: MetricsOptions | None = None, **kwargs) -> MetricsOptions:
        """``base`` (default: the defaults) with the given settings changed."""
        base = cls() if base is None else base
        return base.replace(**kwargs) if kwargs else base

    def to_dict(self) -> dict:
        """JSON-able settings (as stored in each result's ``settings``)."""
        values = ((name, getattr(self, name)) for name in _FIELDS)
        return {name: list(v) if isinstance(v, tuple) else v for name, v in values}

    def resolve(self, context_given: set, latent_given: bool) -> tuple[str, tuple, tuple]:
        """``(estimator, match_on, ipcw_strata)`` with ``"auto"`` and None resolved for
        the context that was given (names in :data:`CONTEXT_KEYS`, and whether a latent
        array was); :class:`OptionError` when a key names context that was not given."""
        match_on = self.match_on
        for m in match_on or ():
            if m in CONTEXT_KEYS and m not in context_given:
                raise OptionError(
                    f"match_on includes {m!r} but no '{m}' context was given "
                    f"(given: {sorted(context_given) or 'none'})"
                )
            if m == "latent" and not latent_given:
                raise OptionError("match_on includes 'latent' but no latent= array was given")
        estimator = self.estimator
        if estimator == "auto":
            estimator = "matched" if (context_given or latent_given or match_on) else "simple"
        if estimator == "matched" and match_on is None:
            match_on = tuple(k for k in CONTEXT_KEYS if k in context_given)
            match_on += ("latent",) if latent_given else ()
        match_on = () if estimator == "simple" else match_on
        if isinstance(self.ipcw_strata, str):  # "auto"
            strata = ("t0",) + tuple(k for k in ("category", "horizon") if k in context_given)
        else:
            strata = self.ipcw_strata
            for key in strata:
                if key in CONTEXT_KEYS and key not in context_given:
                    raise OptionError(
                        f"ipcw_strata includes {key!r} but no '{key}' context was given"
                    )
        return estimator, tuple(match_on), tuple(strata)


_FIELDS = tuple(f.name for f in dataclasses.fields(MetricsOptions))
