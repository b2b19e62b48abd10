"""Aggregating runs over training seeds: rates, paired differences, pooled EPR / PAC.

A table cell such as "success rate over 3 seeds" has two sources of noise: the
tasks each seed was evaluated on, and the seed itself (training). With three
seeds, a Student-t interval over the seed means has 2 degrees of freedom: it is
very wide and, being symmetric, leaves [0, 1]. The functions here give intervals
that respect the range and say which interval they are (``method``):

- :func:`rate_over_seeds` (per-task 0/1 outcomes of each seed):

  * ``"two_level_bootstrap"`` (default): resample seeds, then tasks within each
    resampled seed. Resampling at both levels as is counts the task noise twice
    (once in the spread of the seed means, once in the task resample) and
    over-covers: 97.5-98% at nominal 95% with 3 seeds x 64 tasks and no seed
    effect. Here the seed level carries only the between-seed variance that the
    task noise does not explain, estimated by one-way ANOVA (method of moments):
    ``tau^2 = max(0, (MSB - MSW) / n0)``. Each resampled seed's tasks are drawn
    from that seed's tasks with probability ``c`` and from all tasks otherwise,
    with ``c^2 = tau^2 / B`` (``B``: variance of the seed means around the pooled
    mean, weighted by tasks; ``c`` capped at 1), which shrinks the seed means
    toward the pooled mean by ``c`` (the variance-component adjustment of
    Davison & Hinkley 1997, Sec. 3.8, applied to the outcomes themselves). Each
    replicate is a mean of resampled 0/1 outcomes, so the percentile interval
    lies in [0, 1]. Coverage measured in the tests: 95.5-96.5% at nominal 95%
    (3 seeds x 64 tasks, rates 0.2-0.5).
  * ``"task_bootstrap"``: seeds held fixed, tasks resampled within each seed
    (``c = 0``): the interval for *these* trained models.
  * ``"wilson_pooled"``: the Wilson score interval of all tasks pooled, valid when
    seeds are exchangeable (no seed effect).

- :func:`paired_difference`: the mean difference ``b - a`` of two conditions run
  on the *same* tasks and seeds (correction on vs off, variant vs full), with the
  same two-level (or task) bootstrap applied to the per-task differences, and
  the fraction of replicates above 0.

- :func:`metrics_over_seeds`: EPR / PAC from the episodes of every seed pooled into
  one :func:`~recapa_jax.metrics.metrics_from_arrays` call, the bootstrap
  resampling episodes within each seed (``strata``). EPR and PAC are ratios of
  rates that need many first-error cases; pooled episodes give one estimate with
  enough cases, where per-seed values (and any mean of per-seed ratios) are
  unstable. The interval reflects episode sampling given the trained seeds; it
  does not include between-seed (training) variation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from ..arrays import metrics_from_arrays
from ..estimators.bootstrap import percentile_ci
from ..options import MetricsOptions
from .estimates import MetricsResult, _num

__all__ = [
    "RATE_METHODS",
    "SeedAggregate",
    "metrics_over_seeds",
    "paired_difference",
    "rate_over_seeds",
]

RATE_METHODS = ("two_level_bootstrap", "task_bootstrap", "wilson_pooled")
DIFF_METHODS = ("two_level_bootstrap", "task_bootstrap")
_DESCRIPTION = {
    "two_level_bootstrap": "two-level bootstrap (seeds, then tasks within seeds; "
    "seed level shrunk to the ANOVA between-seed variance), percentile interval",
    "task_bootstrap": "bootstrap of tasks within each seed (seeds fixed), percentile interval",
    "wilson_pooled": "Wilson score interval of all tasks pooled (seeds exchangeable)",
}


@dataclass(frozen=True)
class SeedAggregate:
    """A number aggregated over seeds and tasks, with its interval.

    Attributes:
      value: pooled mean over all tasks of all seeds (a rate, or the mean paired
        difference ``b - a``).
      ci: ``(lo, hi)`` interval at ``confidence``.
      confidence: nominal coverage.
      method: which interval (see the module docstring); ``description`` in words.
      n_seeds, n_tasks: seeds, and tasks over all seeds.
      n_resamples: bootstrap replicates (0 for Wilson).
      seed_values: per-seed means.
      between_seed_sd: ANOVA estimate of the between-seed standard deviation of
        the per-task mean (``tau``; 0 when the seed means vary no more than task
        noise explains; None for one seed).
      p_above_zero: paired differences: fraction of replicates with ``b - a > 0``.
      notes: remarks (one seed, ...).
    """

    value: float
    ci: tuple[float, float]
    confidence: float
    method: str
    n_seeds: int
    n_tasks: int
    n_resamples: int
    seed_values: tuple[float, ...]
    between_seed_sd: float | None
    p_above_zero: float | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def description(self) -> str:
        return _DESCRIPTION[self.method]

    def to_dict(self) -> dict:
        d = {
            "value": _num(self.value),
            "ci": [_num(self.ci[0]), _num(self.ci[1])],
            "confidence": self.confidence,
            "method": self.method,
            "method_description": self.description,
            "n_seeds": self.n_seeds,
            "n_tasks": self.n_tasks,
            "n_resamples": self.n_resamples,
            "seed_values": [_num(v) for v in self.seed_values],
            "between_seed_sd": self.between_seed_sd,
        }
        if self.p_above_zero is not None:
            d["p_above_zero"] = self.p_above_zero
        if self.notes:
            d["notes"] = list(self.notes)
        return d

    def __str__(self) -> str:
        lo, hi = self.ci
        s = (
            f"{self.value:.3f} [{lo:.3f}, {hi:.3f}] ({self.confidence:.0%} {self.method}, "
            f"{self.n_seeds} seeds, {self.n_tasks} tasks)"
        )
        if self.p_above_zero is not None:
            s += f", P(>0) = {self.p_above_zero:.3f}"
        return s


def _per_seed(values, name: str, binary: bool) -> list[np.ndarray]:
    if isinstance(values, np.ndarray) and values.ndim == 2:
        values = list(values)
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
        raise ValueError(f"{name} must be a list of 1-D arrays, one per seed; got {type(values)}")
    if len(values) == 0:
        raise ValueError(f"{name}: no seed given")
    out = []
    for i, v in enumerate(values):
        a = np.asarray(v)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"{name}[{i}] has shape {a.shape}; expected a non-empty 1-D array")
        if a.dtype != bool and not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"{name}[{i}] must be numeric or boolean; got dtype {a.dtype}")
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}[{i}] has NaN/inf values")
        if binary and not np.all((a == 0) | (a == 1)):
            j = int(np.flatnonzero((a != 0) & (a != 1))[0])
            raise ValueError(f"{name}[{i}][{j}] = {float(a[j])!r}; task outcomes must be 0 or 1")
        out.append(a)
    return out


def _check_common(method, methods, confidence, n_resamples) -> None:
    if method not in methods:
        raise ValueError(f"method must be one of {methods}; got {method!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1); got {confidence}")
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, (int, np.integer)):
        raise ValueError(f"n_resamples must be an integer; got {n_resamples!r}")
    if method != "wilson_pooled" and n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1 for a bootstrap; got {n_resamples}")


def _shrink(means: np.ndarray, within_ss: np.ndarray, n: np.ndarray) -> tuple:
    """Shrinkage ``c`` of the seed level and the ANOVA between-seed variance.

    Args:
      means: ``[X, m]`` seed means; within_ss: ``[X, m]`` sums of squares around
        them; n: ``[m]`` tasks per seed.

    Returns:
      ``(c [X], tau2 [X])``.
    """
    m = n.size
    N = n.sum()
    if m < 2:
        return np.zeros(means.shape[0]), np.full(means.shape[0], np.nan)
    grand = (means * n).sum(1, keepdims=True) / N
    ssb = (n * (means - grand) ** 2).sum(1)
    msb = ssb / (m - 1)
    msw = within_ss.sum(1) / max(N - m, 1)
    n0 = (N - (n**2).sum() / N) / (m - 1)
    tau2 = np.maximum(0.0, (msb - msw) / n0)
    b = ssb / N
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(b > 0, np.sqrt(np.minimum(1.0, tau2 / np.where(b > 0, b, 1.0))), 0.0)
    return c, tau2


def _binary_replicates(
    successes: np.ndarray, n: np.ndarray, n_resamples: int, rng, resample_seeds: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Replicates of the pooled rate for ``X`` experiments at once.

    Args:
      successes: ``[X, m]`` successes per seed; n: ``[m]`` tasks per seed.
      n_resamples: ``R``; rng: a NumPy Generator.
      resample_seeds: two-level (True) or tasks within fixed seeds (False).

    Returns:
      ``(replicates [X, R], tau2 [X])``.
    """
    S = np.asarray(successes, dtype=np.float64)
    n = np.asarray(n, dtype=np.int64)
    X, m = S.shape
    rate = S / n
    within = rate * (1 - rate) * n  # sum of squares of 0/1 outcomes around the seed mean
    c, tau2 = _shrink(rate, within, n.astype(np.float64))
    pooled = S.sum(1) / n.sum()
    if resample_seeds and m > 1:
        idx = rng.integers(0, m, size=(X, n_resamples, m))
        cc = c[:, None, None]
        p = (
            cc * np.take_along_axis(rate[:, None, :], idx, axis=2)
            + (1 - cc) * pooled[:, None, None]
        )
        nn = n[idx]
    else:
        p = np.broadcast_to(rate[:, None, :], (X, n_resamples, m))
        nn = np.broadcast_to(n, (X, n_resamples, m))
    draws = rng.binomial(nn, np.clip(p, 0.0, 1.0))
    return draws.sum(2) / nn.sum(2), tau2


def _general_replicates(values: list, n_resamples: int, rng, resample_seeds: bool):
    """Replicates of the pooled mean of arbitrary per-task values (one experiment)."""
    n = np.array([v.size for v in values], dtype=np.int64)
    allv = np.concatenate(values)
    u, inv = np.unique(allv, return_inverse=True)
    seed_of = np.repeat(np.arange(n.size), n)
    counts = np.zeros((n.size, u.size))
    np.add.at(counts, (seed_of, inv.reshape(-1)), 1.0)
    P = counts / n[:, None]
    P0 = counts.sum(0) / n.sum()
    means = P @ u
    within = np.array([((v - mu) ** 2).sum() for v, mu in zip(values, means, strict=True)])
    c, tau2 = _shrink(means[None], within[None], n.astype(np.float64))
    m = n.size
    if resample_seeds and m > 1:
        idx = rng.integers(0, m, size=(n_resamples, m))
        probs = c[0] * P[idx] + (1 - c[0]) * P0
        nn = n[idx]
    else:
        probs = np.broadcast_to(P, (n_resamples, m, u.size))
        nn = np.broadcast_to(n, (n_resamples, m))
    probs = probs / probs.sum(-1, keepdims=True)
    draws = rng.multinomial(nn, probs)
    return (draws @ u).sum(1) / nn.sum(1), tau2[0]


def _wilson(k: float, N: int, confidence: float) -> tuple[float, float]:
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / N
    den = 1 + z * z / N
    center = (p + z * z / (2 * N)) / den
    half = z * math.sqrt(p * (1 - p) / N + z * z / (4 * N * N)) / den
    return max(0.0, center - half), min(1.0, center + half)


def _aggregate(values: list, ci, confidence, method, n_resamples, tau2, p_above_zero=None):
    """The :class:`SeedAggregate` of per-task ``values`` (one array per seed)."""
    n_tasks, tau2 = sum(v.size for v in values), float(tau2)
    one_seed = len(values) == 1 and method == "two_level_bootstrap"
    return SeedAggregate(
        value=float(np.concatenate(values).sum() / n_tasks),
        ci=(float(ci[0]), float(ci[1])),
        confidence=float(confidence),
        method=method,
        n_seeds=len(values),
        n_tasks=n_tasks,
        n_resamples=int(n_resamples),
        seed_values=tuple(float(v.mean()) for v in values),
        between_seed_sd=None if math.isnan(tau2) else math.sqrt(tau2),
        p_above_zero=p_above_zero,
        notes=("one seed: the seed level cannot be resampled; tasks only",) if one_seed else (),
    )


def rate_over_seeds(
    per_seed,
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
    method: str = "two_level_bootstrap",
) -> SeedAggregate:
    """A success rate (or any 0/1 outcome rate) over seeds and tasks: the pooled rate
    (successes / tasks) with an interval in [0, 1].

    Args:
      per_seed: one 1-D 0/1 (or bool) array per seed, the outcome of each task
        that seed was evaluated on (lengths may differ).
      n_resamples: bootstrap replicates (ignored by ``"wilson_pooled"``); seed: seed of
        ``numpy.random.default_rng``; method: see the module docstring.

    Raises:
      ValueError: no seed, an empty or non-1-D array, a value other than 0/1, a bad
        method, confidence or resample count.
    """
    _check_common(method, RATE_METHODS, confidence, n_resamples)
    vals = _per_seed(per_seed, "per_seed", binary=True)
    n = np.array([v.size for v in vals], dtype=np.int64)
    S = np.array([v.sum() for v in vals])
    n_boot = 0 if method == "wilson_pooled" else n_resamples  # Wilson: the ANOVA only
    rng, two_level = np.random.default_rng(seed), method == "two_level_bootstrap"
    rep, tau2 = _binary_replicates(S[None], n, n_boot, rng, resample_seeds=two_level)
    if method == "wilson_pooled":
        ci = _wilson(float(S.sum()), int(n.sum()), confidence)
    else:
        ci = percentile_ci(rep[0], confidence)[:2]
    return _aggregate(vals, ci, confidence, method, n_boot, tau2[0])


def paired_difference(
    a_per_seed,
    b_per_seed,
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
    method: str = "two_level_bootstrap",
) -> SeedAggregate:
    """Mean paired difference ``b - a`` over the same tasks and seeds, with a CI.

    Args:
      a_per_seed, b_per_seed: one 1-D array per seed each (0/1 outcomes or any
        per-task numbers); ``a_per_seed[i][t]`` and ``b_per_seed[i][t]`` must be the
        same task of the same seed (e.g. correction off vs on).
      method: ``"two_level_bootstrap"`` or ``"task_bootstrap"`` (module docstring) on the
        per-task differences: a task is always resampled with both of its outcomes.

    Returns:
      :class:`SeedAggregate` with ``value = mean(b - a)`` over all tasks and
      ``p_above_zero`` = the fraction of replicates with a positive difference.

    Raises:
      ValueError: different numbers of seeds, or seed ``i`` with different task
        counts in ``a`` and ``b`` (the inputs are not aligned task by task).
    """
    _check_common(method, DIFF_METHODS, confidence, n_resamples)
    a = _per_seed(a_per_seed, "a_per_seed", binary=False)
    b = _per_seed(b_per_seed, "b_per_seed", binary=False)
    if len(a) != len(b):
        raise ValueError(
            f"paired_difference needs the same seeds for a and b: {len(a)} seeds in a, "
            f"{len(b)} in b"
        )
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        if x.size != y.size:
            raise ValueError(
                f"seed {i}: a has {x.size} tasks and b has {y.size}; the arrays of one seed "
                "must be aligned task by task (same tasks, same order)"
            )
    d = [y - x for x, y in zip(a, b, strict=True)]
    rng = np.random.default_rng(seed)
    rep, tau2 = _general_replicates(d, n_resamples, rng, method == "two_level_bootstrap")
    ci = percentile_ci(rep, confidence)[:2]
    return _aggregate(d, ci, confidence, method, n_resamples, tau2, float(np.mean(rep > 0)))


_RUN_KEYS = ("errors", "lengths", "subgoal", "horizon", "category", "latent", "case_times")


def _check_runs(runs: Sequence[Mapping]) -> tuple[list, set]:
    """The levels and context keys that every run gives alike."""
    if not runs:
        raise ValueError("metrics_over_seeds: no run given")
    for i, r in enumerate(runs):
        bad = [k for k in r if k not in _RUN_KEYS]
        if bad:
            raise ValueError(f"runs[{i}] has unknown keys {bad}; expected some of {_RUN_KEYS}")
        if "errors" not in r or "lengths" not in r:
            raise ValueError(f"runs[{i}] needs 'errors' and 'lengths'")
    levels, keys = list(runs[0]["errors"]), set(runs[0]) - {"errors", "lengths"}
    for i, r in enumerate(runs):
        if list(r["errors"]) != levels:
            raise ValueError(f"runs[{i}] has levels {list(r['errors'])}; runs[0] has {levels}")
        if set(r) - {"errors", "lengths"} != keys:
            raise ValueError(
                f"runs[{i}] gives context {sorted(set(r) - {'errors', 'lengths'})}"
                f"; runs[0] gives {sorted(keys)}"
            )
    return levels, keys


def metrics_over_seeds(
    runs: Sequence[Mapping],
    *,
    options: MetricsOptions = MetricsOptions(),
    stratify: bool = True,
    label: str = "model",
) -> MetricsResult:
    """EPR / PAC of several seeds' episodes pooled into one estimate.

    Args:
      runs: one mapping per seed with the inputs of
        :func:`~recapa_jax.metrics.metrics_from_arrays`: ``errors`` (level ->
        ``[N_i, T_i]``), ``lengths [N_i]`` and optionally ``subgoal [N_i, T_i]``,
        ``horizon [N_i]``, ``category [N_i]``, ``latent [N_i, T_i, D]``,
        ``case_times`` (level -> ``[N_i]``). Every run must give the same levels
        and the same kinds of context; ``T_i`` may differ (padding is added).
      stratify: resample episodes within each seed (True) or over all pooled
        episodes (False).

    Returns:
      :class:`MetricsResult` over all episodes; ``settings["seeds"]`` holds the
      number of seeds and ``settings["episodes_per_seed"]`` the episode counts.

    Raises:
      ValueError: runs that disagree on levels or context, or malformed arrays.
    """
    levels, keys = _check_runs(runs)
    T = max(np.asarray(r["errors"][lvl]).shape[1] for r in runs for lvl in levels)

    def pooled(arrays, fill=None):
        """The runs' arrays concatenated, per-step ones padded to ``T`` with ``fill(a)``."""
        arrs = [np.asarray(a) for a in arrays]
        if fill is not None:  # pad axis 1 of [N_i, T_i, ...]
            pad = lambda a: [(0, 0), (0, T - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
            arrs = [np.pad(a, pad(a), constant_values=fill(a)) if a.ndim >= 2 else a for a in arrs]
        return np.concatenate(arrs)

    errors = {lvl: pooled((r["errors"][lvl] for r in runs), lambda a: 0) for lvl in levels}
    lengths = pooled(r["lengths"] for r in runs)
    n_per = [int(np.asarray(r["lengths"]).shape[0]) for r in runs]
    fills = {"subgoal": lambda a: a.min(initial=0), "latent": lambda a: 0.0}
    data: dict = {
        key: pooled((r[key] for r in runs), fills.get(key))
        for key in ("horizon", "category", "subgoal", "latent")
        if key in keys
    }
    if "case_times" in keys:
        data["case_times"] = {
            lvl: pooled(r["case_times"][lvl] for r in runs) for lvl in runs[0]["case_times"]
        }
    strata = np.repeat(np.arange(len(runs)), n_per) if stratify else None
    res = metrics_from_arrays(errors, lengths, strata=strata, options=options, label=label, **data)
    boot = "episodes within seeds" if stratify else "episodes"
    for lvl in res.levels.values():
        lvl.settings.update(seeds=len(runs), episodes_per_seed=n_per, bootstrap=boot)
    return res
