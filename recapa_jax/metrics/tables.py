"""Metrics straight from step tables, log files and episode pytrees (both levels)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from .api import metrics_from_arrays
from .logs import EpisodeTable, read_log, steps_to_episodes
from .results import MetricsResult

__all__ = ["injected_case_times", "metrics_from_episodes", "metrics_from_log", "metrics_from_steps"]


def injected_case_times(table: EpisodeTable, level: str) -> tuple[np.ndarray, int]:
    """Case times at injected errors.

    A case is the first step with ``injected`` set whose error flag at ``level``
    is 1 and that has no earlier error at that level.

    Args:
      table: an :class:`EpisodeTable` with an ``injected`` column.
      level: error level.

    Returns:
      ``(t0 [E] int64 with -1 = no case, n_excluded)`` where ``n_excluded``
      counts episodes with an injection that could not be a case.
    """
    if table.injected is None:
        raise ValueError("cases='injected' needs an 'injected' column in the log")
    e = table.errors[level]
    inj = table.injected & e
    has_inj = table.injected.any(axis=1)
    t_inj = np.where(inj.any(axis=1), inj.argmax(axis=1), -1)
    first = np.where(e.any(axis=1), e.argmax(axis=1), -1)
    ok = (t_inj >= 0) & (first == t_inj)
    t0 = np.where(ok, t_inj, -1).astype(np.int64)
    return t0, int((has_inj & ~ok).sum())


def _context_kwargs(table: EpisodeTable, use_context) -> dict:
    keys = ("subgoal", "horizon", "category")
    if use_context is True:
        use = keys
    elif use_context is False or use_context is None:
        use = ()
    else:
        use = tuple(use_context)
        for k in use:
            if k not in keys:
                raise ValueError(f"use_context keys must be some of {keys}; got {k!r}")
            if k not in table.context:
                raise ValueError(f"use_context includes {k!r} but the log has no such column")
    return {k: table.context[k] for k in use if k in table.context}


def metrics_from_steps(
    table,
    *,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    cases: str = "first_error",
    use_context=True,
    label: str | None = None,
    **options,
) -> MetricsResult:
    """EPR / PAC for both levels from a step table.

    Args:
      table: an :class:`EpisodeTable` or a dict of per-step columns
        (``episode, step, error_action, error_subgoal[, subgoal_id, horizon,
        family, injected]``; names configurable through ``columns``), ``[N]`` each.
      columns: logical -> actual column names.
      levels: levels to compute.
      cases: ``"first_error"`` (the paper) or ``"injected"`` (cases at the first
        injected error step; episodes whose injection follows a natural error
        are excluded and counted in the notes).
      use_context: True (all of subgoal / horizon / category present), False, or
        a list of keys: the context used for matching and IPCW strata.
      label: model name (default: the source file name).
      **options: everything :func:`metrics_from_arrays` takes.

    Returns:
      :class:`MetricsResult`.
    """
    if not isinstance(table, EpisodeTable):
        table = steps_to_episodes(table, columns=columns, levels=levels)
    missing = [lvl for lvl in levels if lvl not in table.errors]
    if missing:
        raise ValueError(f"levels {missing} were not read from {table.source}")
    if cases not in ("first_error", "injected"):
        raise ValueError(f"cases must be 'first_error' or 'injected'; got {cases!r}")
    ctx = _context_kwargs(table, use_context)
    case_times = None
    excluded = {}
    if cases == "injected":
        case_times = {}
        for lvl in levels:
            case_times[lvl], excluded[lvl] = injected_case_times(table, lvl)
    res = metrics_from_arrays(
        {lvl: table.errors[lvl] for lvl in levels},
        table.lengths,
        case_times=case_times,
        label=label or table.source,
        **ctx,
        **options,
    )
    for lvl in levels:
        r = res[lvl]
        r.settings["context_columns"] = sorted(ctx)
        r.settings["source"] = table.source
        if cases == "injected":
            r.settings["cases"] = "injected"
            if excluded[lvl]:
                r.notes.append(
                    f"cases='injected': {excluded[lvl]} episodes with an injection are not cases "
                    "(an earlier natural error, or no error flag at this level on the injection)"
                )
        r.notes.extend(table.notes)
    return res


def metrics_from_log(
    path,
    *,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    format: str | None = None,
    step_base: int | None = None,
    **options,
) -> MetricsResult:
    """:func:`read_log` then :func:`metrics_from_steps` (same options)."""
    table = read_log(path, columns=columns, levels=levels, format=format, step_base=step_base)
    return metrics_from_steps(table, levels=levels, **options)


def metrics_from_episodes(episodes, *, levels=("action", "subgoal"), **options) -> MetricsResult:
    """EPR / PAC from an ``Episodes``-like object (``recapa_jax.data.episodes``).

    Duck-typed (no JAX import): reads ``error_action [E, T]``, ``error_subgoal
    [E, T]``, ``lengths [E]``, and when present ``subgoal_index [E, T]``,
    ``horizon [E]`` and ``family [E, S]`` (the family of each subgoal, taken at
    each step's subgoal as the category).

    Args:
      episodes: the object.
      levels: levels to compute.
      **options: everything :func:`metrics_from_arrays` takes.

    Returns:
      :class:`MetricsResult`.
    """
    errs = {lvl: np.asarray(getattr(episodes, f"error_{lvl}")) for lvl in levels}
    L = np.asarray(episodes.lengths)
    kw = {}
    sub = getattr(episodes, "subgoal_index", None)
    if sub is not None:
        kw["subgoal"] = np.asarray(sub)
    hor = getattr(episodes, "horizon", None)
    if hor is not None:
        kw["horizon"] = np.asarray(hor)
    fam = getattr(episodes, "family", None)
    if fam is not None and sub is not None:
        fam = np.asarray(fam)
        s = np.clip(np.asarray(sub), 0, fam.shape[1] - 1)
        kw["category"] = np.take_along_axis(fam, s, axis=1)
    for k in list(kw):
        if k in options:
            kw.pop(k)
    return metrics_from_arrays(errs, L, **kw, **options)
