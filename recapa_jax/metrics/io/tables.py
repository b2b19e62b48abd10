"""Metrics straight from step tables, log files and episode pytrees (every level)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..arrays import injected_case_times_from_arrays, metrics_from_arrays
from ..options import CONTEXT_KEYS, MetricsOptions, OptionError
from ..reporting.estimates import MetricsResult
from .episodes import EpisodeTable, read_log, steps_to_episodes

__all__ = ["injected_case_times", "metrics_from_episodes", "metrics_from_log", "metrics_from_steps"]

CASES = ("first_error", "injected")


def injected_case_times(table: EpisodeTable, level: str) -> tuple[np.ndarray, int]:
    """Case times at the injected errors of ``table``: ``(t0 [E] with -1 = no case,
    n_excluded)`` (see :func:`~recapa_jax.metrics.injected_case_times_from_arrays`)."""
    if table.injected is None:
        raise OptionError("cases='injected' needs an 'injected' column in the log")
    return injected_case_times_from_arrays(table.errors[level], table.injected, table.lengths)


def _check_cases(cases: str) -> None:
    if cases not in CASES:
        raise OptionError(f"cases must be 'first_error' or 'injected'; got {cases!r}")


def _context_kwargs(table: EpisodeTable, use_context) -> dict:
    if use_context is True:  # every context column the log has, unchecked
        use_context = [k for k in CONTEXT_KEYS if k in table.context]
    use = tuple(use_context or ())
    for k in use:
        if k not in CONTEXT_KEYS:
            raise OptionError(f"use_context keys must be some of {CONTEXT_KEYS}; got {k!r}")
        if k not in table.context:
            raise OptionError(f"use_context includes {k!r} but the log has no such column")
    return {k: table.context[k] for k in use}


def metrics_from_steps(
    table,
    *,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    cases: str = "first_error",
    use_context=True,
    label: str | None = None,
    options: MetricsOptions | None = None,
    **option_kwargs,
) -> MetricsResult:
    """EPR / PAC for every level from a step table.

    With a rollout's padded arrays, this gives the same numbers as
    :func:`~recapa_jax.metrics.metrics_from_arrays` on those arrays (same options
    and seed), when the table lists the valid steps of every episode in episode
    order and the category is per episode.

    Args:
      table: an :class:`EpisodeTable` or a dict of per-step columns
        (``episode, step, error_action, error_subgoal[, subgoal_id, horizon,
        family, injected]``; names configurable through ``columns``), ``[N]`` each.
      cases: ``"first_error"`` (the paper) or ``"injected"`` (cases at the first
        injected error step; episodes whose injection follows a natural error
        are excluded and counted in the notes).
      use_context: True (all of subgoal / horizon / category present), False, or
        a list of keys: the context used for matching and IPCW strata.
      label: model name (default: the source file name).
      **option_kwargs: single :class:`MetricsOptions` fields overriding ``options``
        (``k=5``, ``n_resamples=200``, ...).
    """
    opts = MetricsOptions.from_kwargs(options, **option_kwargs)
    _check_cases(cases)
    if not isinstance(table, EpisodeTable):
        table = steps_to_episodes(table, columns=columns, levels=levels)
    if missing := [lvl for lvl in levels if lvl not in table.errors]:
        raise ValueError(f"levels {missing} were not read from {table.source}")
    ctx = _context_kwargs(table, use_context)
    inj = {lvl: injected_case_times(table, lvl) for lvl in levels} if cases == "injected" else {}
    res = metrics_from_arrays(
        {lvl: table.errors[lvl] for lvl in levels},
        table.lengths,
        case_times={lvl: t0 for lvl, (t0, _) in inj.items()} or None,
        options=opts,
        label=label or table.source,
        **ctx,
    )
    for lvl in levels:  # the source, the context used and the injected cases
        r = res[lvl]
        r.settings.update(context_columns=sorted(ctx), source=table.source)
        if lvl in inj:
            r.settings["cases"] = "injected"
            if n_excluded := inj[lvl][1]:
                r.notes.append(
                    f"cases='injected': {n_excluded} episodes with an injection are not cases "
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
    cases: str = "first_error",
    use_context=True,
    label: str | None = None,
    options: MetricsOptions | None = None,
    **option_kwargs,
) -> MetricsResult:
    """:func:`read_log` then :func:`metrics_from_steps` (the same arguments).

    The settings are validated before the file is read.
    """
    opts = MetricsOptions.from_kwargs(options, **option_kwargs)
    _check_cases(cases)
    table = read_log(path, columns=columns, levels=levels, format=format, step_base=step_base)
    return metrics_from_steps(
        table, levels=levels, cases=cases, use_context=use_context, label=label, options=opts
    )


def metrics_from_episodes(
    episodes, *, levels=("action", "subgoal"), options: MetricsOptions | None = None, **kwargs
) -> MetricsResult:
    """EPR / PAC from an ``Episodes``-like object (``recapa_jax.episodes``).

    Duck-typed (no JAX import): reads ``error_action [E, T]``, ``error_subgoal
    [E, T]``, ``lengths [E]``, and when present ``subgoal_index [E, T]`` (subgoal
    context), ``horizon [E]`` and ``family [E, S]``. The category of an episode is
    the family of its first clause, ``family[:, 0]`` (the one definition of an
    episode's task family: ``recapa_jax.envs.tasks.episode_family``).

    Args:
      **kwargs: context arrays overriding the object's (``subgoal``, ``horizon``,
        ``category``, ``latent``), ``case_times``, ``label``, ``strata``, or single
        :class:`MetricsOptions` fields.
    """
    errs = {lvl: np.asarray(getattr(episodes, f"error_{lvl}")) for lvl in levels}
    attrs = {"subgoal": "subgoal_index", "horizon": "horizon", "category": "family"}
    data = {
        k: np.asarray(v) for k, a in attrs.items() if (v := getattr(episodes, a, None)) is not None
    }
    if "category" in data and data["category"].ndim == 2:
        data["category"] = data["category"][:, 0]
    overrides = ("subgoal", "horizon", "category", "latent", "case_times", "label", "strata")
    data.update({key: kwargs.pop(key) for key in overrides if key in kwargs})
    opts = MetricsOptions.from_kwargs(options, **kwargs)
    return metrics_from_arrays(errs, np.asarray(episodes.lengths), options=opts, **data)
