"""The array entry point: EPR, PAC and their summaries with bootstrap CIs from padded
episode arrays, every error level at once (:func:`metrics_from_arrays`; the levels share
the resamples, so level differences are paired) or one (:func:`error_propagation`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from .estimators.bootstrap import bootstrap_weights
from .estimators.epr import PreparedLevel, estimate_rates, matching_cells, prepare_level
from .estimators.indicators import (
    CensoringReport,
    _first_error_times,
    as_error_matrix,
    censoring_guard,
    encode_context_compact,
)
from .options import MetricsOptions
from .reporting.assemble import level_result
from .reporting.estimates import LevelResult, MetricsResult

__all__ = ["error_propagation", "injected_case_times_from_arrays", "metrics_from_arrays"]

_CONTEXT_ARGS = ("subgoal", "horizon", "category", "latent", "strata")


def _per_episode_if_constant(codes: np.ndarray, L: np.ndarray) -> np.ndarray:
    """``[E, T]`` codes constant over each episode's valid steps -> ``[E]``.

    A log reader sees such a column as one value per episode, so the array and
    the step-table paths give the same matching cells (in the same order).
    """
    if codes.ndim != 2 or codes.shape[1] == 0:
        return codes
    valid = np.arange(codes.shape[1])[None, :] < L[:, None]
    return codes[:, 0].copy() if np.all((codes == codes[:, :1]) | ~valid) else codes


def metrics_from_arrays(
    errors: Mapping,
    lengths=None,
    *,
    mask=None,
    subgoal=None,
    horizon=None,
    category=None,
    latent=None,
    case_times: Mapping | None = None,
    strata=None,
    options: MetricsOptions = MetricsOptions(),
    label: str = "model",
) -> MetricsResult:
    """EPR, PAC and summaries with bootstrap CIs for several error levels at once.

    Args:
      errors: level name -> ``[E, T]`` 0/1 error indicators (e.g.
        ``{"action": ea, "subgoal": es}``); all levels share lengths and context.
        Values on padding (``t >= lengths[i]``) are ignored.
      lengths: ``[E]`` valid steps per episode (or ``mask [E, T]``, a prefix per row;
        neither = every episode has ``T`` steps).
      subgoal: ``[E, T]`` (or ``[E]``) subgoal id per step (matching / strata key).
      horizon: ``[E]`` (or ``[E, T]``) task horizon; binned by ``options.horizon_bins``.
      category: ``[E]`` (or ``[E, T]``) scene / task category.
      latent: ``[E, T, D]`` latent state per step (nearest-neighbour matching).
      case_times: level -> ``[E]`` case times replacing the first error (``-1`` = no
        case); each must be an error step with no earlier error at that level.
      strata: ``[E]`` labels; the bootstrap then resamples episodes within each
        label (e.g. the training seed of each episode when runs are pooled).
      label: model name used in tables, plots and comparisons.

    Raises:
      ValueError: malformed arrays, context that the options need but that was not
        given, bad case times.
    """
    if not isinstance(options, MetricsOptions):
        raise ValueError(f"options must be a MetricsOptions; got {type(options).__name__}")
    levels, L = _error_levels(errors, lengths, mask)
    E, T = next(iter(levels.values())).shape
    # lags beyond the longest episode are never observed: compute up to there only
    K = max(1, min(options.max_lag, int(L.max()) - 1))
    contexts = _contexts(dict(subgoal=subgoal, horizon=horizon, category=category), L, T, options)
    latent, strata = _latent_and_strata(latent, strata, L, E, T)
    prepared = _prepare_levels(levels, L, K, contexts, latent, strata, case_times, options)
    point, replicates = _rates({n: lv.prep for n, lv in prepared.items()}, E, options, strata)
    pac_lags = np.arange(options.slope_range[0], options.slope_range[1] + 1)
    out = {}
    for name, lv in prepared.items():
        rates = (point[name], replicates.pop(name))
        out[name] = level_result(
            name, lv.prep, *rates, lv.settings, lv.censor, options, pac_lags, L, lv.t0
        )
    return MetricsResult(levels=out, label=label)


def _error_levels(errors, lengths, mask) -> tuple[dict, np.ndarray]:
    """``errors`` as ``{level: [E, T] bool}`` of one shape, and the lengths ``[E]``."""
    if not isinstance(errors, Mapping) or not errors:
        raise ValueError("errors must be a non-empty mapping level -> [E, T] array")
    levels, shape, L = {}, None, None
    for name, arr in errors.items():
        e, L_i = as_error_matrix(arr, lengths, mask, name=f"errors['{name}']")
        if shape is None:
            shape, L = e.shape, L_i
        elif e.shape != shape:
            raise ValueError(f"errors['{name}'] has shape {e.shape}; other levels have {shape}")
        levels[name] = e
    if shape[0] == 0 or shape[1] == 0:
        raise ValueError(f"errors has shape {shape}: no episodes or no steps to measure")
    return levels, L


def _contexts(given: dict, L: np.ndarray, T: int, options: MetricsOptions) -> dict:
    """Context codes, ``[E]`` when constant over each episode, else ``[E, T]``."""
    contexts = {}
    for key, val in given.items():
        if val is not None:
            bins = options.horizon_bins if key == "horizon" else None
            codes = encode_context_compact(val, L, T, name=key, bins=bins)
            contexts[key] = _per_episode_if_constant(codes, L)
    return contexts


def _latent_and_strata(latent, strata, L: np.ndarray, E: int, T: int) -> tuple:
    """``latent [E, T, D]`` (finite at valid steps) and ``strata [E]`` as arrays (or None)."""
    if latent is not None:
        latent = np.asarray(latent)
        if latent.ndim != 3 or latent.shape[:2] != (E, T):
            raise ValueError(f"latent has shape {latent.shape}; expected ({E}, {T}, D)")
        if not np.all(np.isfinite(latent[np.arange(T)[None, :] < L[:, None]])):
            raise ValueError("latent has NaN/inf at a valid step")
    if strata is not None:
        strata = np.asarray(strata)
        if strata.shape != (E,):
            raise ValueError(f"strata has shape {strata.shape}; expected ({E},), one per episode")
    return latent, strata


def _settings(options: MetricsOptions, estimator, match_on, ipcw_strata, strata) -> dict:
    """The JSON-able settings stored in every level's result."""
    settings = {  # the options' fields, some resolved, then what was used
        **options.to_dict(),
        "estimator": estimator,
        "match_on": list(match_on),
        "ipcw_strata": list(ipcw_strata) if options.ipcw else [],
        "pac_range": list(options.slope_range),
        "lags": list(options.lags),
        "bootstrap": "episodes" if strata is None else "episodes within strata",
        "cases": "first_error",
        "control_definition": (
            "error-free prefix steps (e = 0 up to and including t~) with t~+k inside the episode"
        ),
    }
    del settings["k"]
    return settings


class _Level(NamedTuple):
    """One level ready for estimation: statistics, case times ``[E]``, censoring report
    and settings."""

    prep: PreparedLevel
    t0: np.ndarray
    censor: CensoringReport
    settings: dict


def _prepare_levels(levels, L, K, contexts, latent, strata, case_times, options) -> dict:
    """Every level's :class:`_Level`, with the estimator and matching resolved for the
    context given."""
    E, T = next(iter(levels.values())).shape
    estimator, match_on, ipcw_strata = options.resolve(set(contexts), latent is not None)
    settings = _settings(options, estimator, match_on, ipcw_strata, strata)
    matched = estimator == "matched"
    prepare = dict(  # the levels share the matching cells
        estimator=estimator,
        contexts=contexts,
        latent=latent,
        match_on=match_on,
        ipcw_strata=ipcw_strata if options.ipcw else None,
        options=options,
        cells=matching_cells(contexts, match_on, E, T, options.time_bin_width) if matched else None,
    )
    return {
        name: _prepare(name, e, L, K, case_times, settings, options, prepare)
        for name, e in levels.items()
    }


def _prepare(name, e, L, K, case_times, settings, options, prepare: dict) -> _Level:
    first = _first_error_times(e)
    t0, s = first, dict(settings)
    if case_times is not None and name in case_times:
        t0 = _check_case_times(case_times[name], e, L, first, name)
        s["cases"] = "given"
    prep = prepare_level(e, L, t0, K, first_error=first, **prepare)
    lags, q = list(options.lags) + list(options.windows), options.censoring_quantile
    censor = censoring_guard(t0, L, lags, quantile=q, warn=options.warn, label=name)
    return _Level(prep, t0, censor, s)


def _rates(preps: dict, E: int, options: MetricsOptions, strata) -> tuple[dict, dict]:
    """Point rates ``[1, K]`` and bootstrap replicates ``[R, K]`` of every level; the
    levels share each resample (their differences are paired)."""
    point = {
        name: estimate_rates(p, np.ones((1, E), dtype=np.float64)) for name, p in preps.items()
    }
    blocks: dict = {name: [] for name in preps}
    weights = bootstrap_weights(E, options.n_resamples, options.seed, dtype=np.uint8, strata=strata)
    for W in weights:
        for name, p in preps.items():
            blocks[name].append(estimate_rates(p, W, counts=False))
    replicates = {}
    for name in preps:
        parts = blocks.pop(name)  # each level's blocks freed once concatenated
        replicates[name] = {
            key: np.concatenate([b[key] for b in parts]) if parts else np.zeros((0,) + v.shape[1:])
            for key, v in point[name].items()
        }
    return point, replicates


def _check_case_times(ct, e, L, first, name) -> np.ndarray:
    ct = np.asarray(ct)
    E = e.shape[0]
    if ct.shape != (E,) or not np.issubdtype(ct.dtype, np.integer):
        raise ValueError(f"case_times['{name}'] must be [E]={E} integers (-1 = no case)")
    ct = ct.astype(np.int64)
    has = ct >= 0
    if np.any(ct[has] >= L[has]) or np.any(ct < -1):
        i = int(np.flatnonzero((has & (ct >= L)) | (ct < -1))[0])
        raise ValueError(f"case_times['{name}'][{i}] = {ct[i]} is not a step of episode {i}")
    idx = np.flatnonzero(has)
    not_err = idx[~e[idx, ct[idx]]]
    if not_err.size:
        i = int(not_err[0])
        raise ValueError(f"case_times['{name}'][{i}] = {ct[i]} is not an error step (e = 0 there)")
    prior = idx[first[idx] < ct[idx]]
    if prior.size:
        i = int(prior[0])
        raise ValueError(
            f"case_times['{name}'][{i}] = {ct[i]} but episode {i} has an earlier error at step "
            f"{first[i]}; a case must be a first error ({prior.size} such episodes)"
        )
    return ct


def injected_case_times_from_arrays(
    errors, injected, lengths=None, *, mask=None
) -> tuple[np.ndarray, int]:
    """Case times at injected errors, for ``case_times=`` of :func:`metrics_from_arrays`.

    Episode ``i``'s case is its first step that carries an injection *and* an error
    at this level, provided no error at this level comes before it (a case must be
    a first error). Episodes with an injection that fails this (an earlier natural
    error, or no error flag on any injected step) are no case and are counted.

    Args:
      errors, injected: ``[E, T]`` 0/1 errors of one level, and where errors were
        injected; lengths: ``[E]`` (or ``mask [E, T]``).

    Returns:
      ``(t0 [E] int64 with -1 = no case, n_excluded)``.
    """
    e, L = as_error_matrix(errors, lengths, mask, name="errors")
    inj, _ = as_error_matrix(injected, L, name="injected")
    inj_err = inj & e
    has_inj = inj.any(axis=1)
    t_inj = np.where(inj_err.any(axis=1), inj_err.argmax(axis=1), -1)
    first = _first_error_times(e)
    ok = (t_inj >= 0) & (first == t_inj)
    t0 = np.where(ok, t_inj, -1).astype(np.int64)
    return t0, int((has_inj & ~ok).sum())


def error_propagation(
    errors,
    lengths=None,
    *,
    mask=None,
    level: str = "action",
    case_times=None,
    options: MetricsOptions | None = None,
    **kwargs,
) -> LevelResult:
    """:func:`metrics_from_arrays` for one level: ``errors [E, T]``, ``case_times [E]``.

    ``**kwargs`` are the context arrays and ``label`` of :func:`metrics_from_arrays`
    and any :class:`MetricsOptions` field (``k=5``, ...), which overrides ``options``.
    """
    data = {key: kwargs.pop(key) for key in _CONTEXT_ARGS if key in kwargs}
    label = kwargs.pop("label", "model")
    opts = MetricsOptions.from_kwargs(options, **kwargs)
    ct = None if case_times is None else {level: case_times}
    res = metrics_from_arrays(
        {level: errors}, lengths, mask=mask, case_times=ct, options=opts, label=label, **data
    )
    return res[level]
