"""Step-level logs (JSONL / CSV / dict of columns) to episode arrays.

A log has one row per step; :data:`DEFAULT_COLUMNS` lists its logical columns with their
default names and meanings. Map other names with ``columns={"episode": "traj_id", ...}``
(CLI: ``--column episode=traj_id``); map an optional column to ``None`` to ignore it.
Episode ids keep their type: in a JSON log ``1`` and ``"1"`` are two episodes (a note
says so when a column mixes numbers and strings); CSV fields are text. Rows of different
episodes may interleave (vectorised rollouts log step-major); within an episode, steps
must run ``base, base+1, ...`` without gaps or repeats, where ``base`` is the smallest
step in the log (0 or 1 usually) -- an episode starting elsewhere is reported as an id
that changed mid-episode.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..estimators.indicators import factorize
from .readers import read_columns

__all__ = ["DEFAULT_COLUMNS", "LEVEL_COLUMNS", "EpisodeTable", "read_log", "steps_to_episodes"]

DEFAULT_COLUMNS = {  # logical column -> its default name in a log
    "episode": "episode",  # episode id (any label)
    "step": "step",  # step index; consecutive within an episode
    "error_action": "error_action",  # action-level error flag (0/1, true/false)
    "error_subgoal": "error_subgoal",  # subgoal-level error flag
    "subgoal": "subgoal_id",  # optional: subgoal id of the step
    "horizon": "horizon",  # optional: task horizon (per episode)
    "category": "family",  # optional: task family / scene category
    "injected": "injected",  # optional: the step carries an injected error
}
LEVEL_COLUMNS = {"action": "error_action", "subgoal": "error_subgoal"}
_TRUE, _FALSE = {"1", "true", "1.0", "t", "yes", "y"}, {"0", "false", "0.0", "f", "no", "n"}


@dataclass
class EpisodeTable:
    """Episode-major view of a step log.

    Attributes:
      episode_ids: ``[E]`` episode labels in order of first appearance.
      lengths: ``[E]`` int64 steps per episode.
      errors: level -> ``[E, T]`` bool (False on padding).
      context: key (``subgoal`` / ``horizon`` / ``category``) -> ``[E]`` when
        constant within every episode, else ``[E, T]``.
      injected: ``[E, T]`` bool or None.
      source: file name or ``"table"``.
      notes: remarks made while reading.
    """

    episode_ids: np.ndarray
    lengths: np.ndarray
    errors: dict
    context: dict = field(default_factory=dict)
    injected: np.ndarray | None = None
    source: str = "table"
    notes: list = field(default_factory=list)

    @property
    def n_episodes(self) -> int:
        return int(self.lengths.shape[0])

    @classmethod
    def from_arrays(
        cls, errors: Mapping, lengths, *, injected=None, source: str = "table", **context
    ) -> EpisodeTable:
        """The table of padded episode arrays as they are (no step table in between):
        ``errors`` level -> ``[E, T]`` and ``injected [E, T]`` flags (masked to False past
        ``lengths [E]``), ``**context`` ``subgoal [E, T]``, ``horizon [E]``, ``category
        [E]`` (None = absent)."""
        lengths = np.asarray(lengths, dtype=np.int64)
        first = np.asarray(next(iter(errors.values())))
        inside = np.arange(first.shape[1])[None, :] < lengths[:, None]
        return cls(
            episode_ids=np.arange(lengths.shape[0]),
            lengths=lengths,
            errors={lvl: np.asarray(e, dtype=bool) & inside for lvl, e in errors.items()},
            context={k: np.asarray(v) for k, v in context.items() if v is not None},
            injected=None if injected is None else np.asarray(injected, dtype=bool) & inside,
            source=source,
        )

    def subset(self, idx) -> EpisodeTable:
        """Episodes ``idx`` (indices or a boolean ``[E]`` mask), same padding."""
        idx = np.asarray(idx)
        return replace(
            self,
            episode_ids=self.episode_ids[idx],
            lengths=self.lengths[idx],
            errors={k: v[idx] for k, v in self.errors.items()},
            context={k: v[idx] for k, v in self.context.items()},
            injected=None if self.injected is None else self.injected[idx],
            notes=list(self.notes),
        )


def _py(x):
    """A NumPy scalar as a plain Python value (for readable messages)."""
    x = x.item() if hasattr(x, "item") else x
    return x.decode("utf-8", "replace") if isinstance(x, bytes) else x


def _resolve_columns(columns: Mapping | None) -> dict:
    if bad := [k for k in columns or {} if k not in DEFAULT_COLUMNS]:
        raise ValueError(
            f"unknown logical column {bad[0]!r}; expected one of {list(DEFAULT_COLUMNS)}"
        )
    return {**DEFAULT_COLUMNS, **(columns or {})}


def _as_column(values) -> np.ndarray:
    """A 1-D array of one column; a list mixing strings and other values stays typed."""
    arr = np.asanyarray(values)  # an array as it is
    if isinstance(values, (list, tuple)) and (
        arr.ndim != 1 or (arr.dtype.kind in "US" and not all(isinstance(v, str) for v in values))
    ):
        arr = np.fromiter(values, dtype=object)
    return arr


def _text(arr: np.ndarray) -> np.ndarray:
    """``S`` (UTF-8) text as ``str``; anything else unchanged."""
    return np.char.decode(arr, "utf-8") if arr.dtype.kind == "S" else arr


def _typed_key(v):
    """Hashable key that keeps a JSON value's type: ``1`` and ``"1"`` differ, ``1 == 1.0``."""
    kinds = (("bool", bool), ("number", (int, float)), ("string", str), ("null", type(None)))
    if kind := next((kind for kind, types in kinds if isinstance(v, types)), None):
        return (kind, v)
    try:
        hash(v)
    except TypeError:
        return ("other", repr(v))
    return ("other", v)


def _codes(arr: np.ndarray) -> np.ndarray:
    """Codes of the values: sorted (:func:`factorize`), or for an object array by typed
    key in order of first appearance."""
    if arr.dtype != object:
        return factorize(arr)
    table: dict = {}
    return np.array([table.setdefault(_typed_key(v), len(table)) for v in arr.tolist()], np.int64)


def _episode_codes(ep: np.ndarray):
    """Episode index of each row, numbered by first appearance.

    Returns:
      ``(code [N] int32/int64, first_row [E], order)`` where ``order`` sorts rows by
      episode (stably) and is None when the rows already come grouped by episode.
    """
    n = ep.shape[0]
    cmp = _codes(ep) if ep.dtype == object else ep  # typed keys of JSON values
    run_start = np.flatnonzero(np.r_[True, cmp[1:] != cmp[:-1]])
    run_len = np.diff(np.r_[run_start, n])
    rc = _codes(ep[run_start])  # id code of each run: 0 .. n_ids - 1, every one present
    n_ids = int(rc.max()) + 1 if rc.size else 0
    itype = np.int32 if n < (1 << 31) else np.int64
    if n_ids == run_start.size:  # one contiguous run per episode
        return np.repeat(np.arange(n_ids, dtype=itype), run_len), run_start, None
    first_run = np.full(n_ids, run_start.size, dtype=np.int64)  # of each id
    np.minimum.at(first_run, rc, np.arange(run_start.size))
    by_first = np.argsort(first_run)  # ids in order of first appearance
    code = np.repeat(np.argsort(by_first).astype(itype)[rc], run_len)  # (the inverse order)
    return code, run_start[first_run[by_first]], np.argsort(code, kind="stable")


def _flag_value(v) -> bool | None:
    """One flag: a bool, 0 / 1 or a spelling of true / false (None: none of these)."""
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and v in (0, 1):
        return bool(v)
    s = str(v).strip().lower()
    return True if s in _TRUE else (False if s in _FALSE else None)


def _parse_flag(values, name: str, rows) -> np.ndarray:
    arr = _as_column(values)
    if arr.dtype == bool:
        return arr
    if np.issubdtype(arr.dtype, np.number):
        out, ok = arr == 1, (arr == 1) | (arr == 0)
    elif arr.dtype == object:  # mixed JSON values, one by one
        flags = [_flag_value(v) for v in arr.tolist()]
        out = np.array([f is True for f in flags], dtype=bool)
        ok = np.array([f is not None for f in flags], dtype=bool)
    else:  # text: each distinct spelling once, in order of first appearance
        out, ok = np.zeros(arr.shape, dtype=bool), np.zeros(arr.shape, dtype=bool)
        while not ok.all():
            j = int(np.argmin(ok))  # the first row not read yet
            flag = _flag_value(_py(arr[j]))
            if flag is None:
                break
            same = arr == arr[j]
            out, ok = out | (same & flag), ok | same
    if not ok.all():
        j = int(np.argmin(ok))
        v = arr[j] if arr.dtype == object else _py(arr[j])
        raise ValueError(f"column '{name}' {rows(j)} has value {v!r}; expected 0/1 or true/false")
    return out


def _parse_steps(values, name: str, rows) -> np.ndarray:
    arr = _maybe_numeric(values)
    if arr.dtype.kind in "iu" or (arr.dtype.kind == "f" and _integral(arr)):
        return arr.astype(np.int64)
    out = np.empty(arr.shape[0], dtype=np.int64)  # text, mixed or a bad number: one by one
    for j, v in enumerate(arr.tolist()):
        v = _py(v)
        try:
            f = float(v)
        except (TypeError, ValueError):
            f = math.nan
        if isinstance(v, bool) or not math.isfinite(f) or f != int(f):
            raise ValueError(f"column '{name}' {rows(j)} has value {v!r}; expected an integer step")
        out[j] = int(f)
    return out


def _maybe_numeric(values) -> np.ndarray:
    """Numbers stay numbers; text that is all numeric becomes numbers (ints when
    integral); other text stays text; mixed JSON values stay objects."""
    arr = _as_column(values)
    if arr.dtype.kind in "biuf":
        return arr
    py = None if arr.dtype.kind in "SU" else arr.tolist()  # JSON values (object arrays)
    try:
        f = arr.astype(np.float64) if py is None else np.array([float(v) for v in py])
    except (TypeError, ValueError):
        return arr  # labels (decoded to str once reduced to episodes)
    if py is not None and any(isinstance(v, (str, bool)) or v is None for v in py):
        return arr
    return f.astype(np.int64) if _integral(f) else f


def _integral(f: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(f) & (f == np.round(f))))


def _note_mixed(arr: np.ndarray, name: str, notes: list) -> None:
    """Note a JSON column that mixes strings and other values (distinct labels)."""
    kinds = {_typed_key(v)[0] for v in arr.tolist()} if arr.dtype == object else set()
    if "string" in kinds and len(kinds) > 1:
        notes.append(
            f"column '{name}' mixes strings and other JSON values ({', '.join(sorted(kinds))}); "
            'they are distinct labels (1 and "1" are two different ids)'
        )


def steps_to_episodes(
    rows: Mapping,
    *,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    step_base: int | None = None,
    source: str = "table",
    row_numbers: np.ndarray | None = None,
    available: Sequence[str] | None = None,
) -> EpisodeTable:
    """Per-step columns (``rows``: name -> ``[N]`` values, e.g. a rollout's NumPy arrays
    or a parsed log) as an :class:`EpisodeTable` of ``E`` episodes, in order of first
    appearance, padded to the longest.

    ``columns`` maps logical to actual names (:data:`DEFAULT_COLUMNS`); ``step_base`` is
    the first step of every episode (default: the smallest step); ``row_numbers [N]``
    (file lines) and ``available`` (every column of the source) are for the messages.

    Raises:
      ValueError: empty table, missing or ragged column, non-binary flag, steps out of
        order / duplicated / with gaps / not starting at ``step_base``, or a horizon
        that changes within an episode.
    """
    cols = _resolve_columns(columns)
    _check_columns(rows, cols, levels, source, available)
    lines = None if row_numbers is None else np.asarray(row_numbers)

    def rows_of(j):  # how a message names row j: its file line if known
        return f"at row {int(j)}" if lines is None else f"at line {int(lines[j])}"

    notes: list[str] = []
    layout = _layout(rows, cols, step_base, source, rows_of, notes)

    def flags(name):
        return layout.grid(_parse_flag(rows[name], name, rows_of), fill=False)

    errors = {lvl: flags(cols[LEVEL_COLUMNS[lvl]]) for lvl in levels}
    context = {  # an optional column mapped to None is not in rows
        key: _context(rows[cols[key]], cols[key], key, layout, source, notes)
        for key in ("subgoal", "horizon", "category")
        if cols[key] in rows
    }
    inj = flags(cols["injected"]) if cols["injected"] in rows else None
    return EpisodeTable(layout.episode_ids, layout.lengths, errors, context, inj, source, notes)


@dataclass
class _Layout:
    """Where each row goes: episode ``code [N]`` and step ``pos [N]`` in an ``[E, T]`` grid."""

    episode_ids: np.ndarray
    lengths: np.ndarray
    first_row: np.ndarray
    code: np.ndarray
    pos: np.ndarray

    def grid(self, values: np.ndarray, fill) -> np.ndarray:
        """Per-row values ``[N]`` placed in an ``[E, T]`` grid (``fill`` on padding)."""
        shape = (self.lengths.shape[0], int(self.lengths.max()))
        if values.dtype == object:
            grid = np.full(shape, None, dtype=object)
        elif values.dtype.kind in "SU" or fill is False:
            grid = np.zeros(shape, dtype=values.dtype)
        else:
            grid = np.full(shape, fill, dtype=np.result_type(values.dtype, np.int32))
        grid[self.code, self.pos] = values
        return grid


def _layout(rows: Mapping, cols: dict, step_base, source: str, rows_of, notes) -> _Layout:
    """Episodes (in order of first appearance) and step positions of the rows, with the
    steps of every episode checked."""
    ep = _as_column(rows[cols["episode"]])
    if ep.ndim != 1:
        raise ValueError(f"{source}: column '{cols['episode']}' must be 1-D")
    _note_mixed(ep, cols["episode"], notes)
    steps = _parse_steps(rows[cols["step"]], cols["step"], rows_of)
    code, first_row, order = _episode_codes(ep)
    episode_ids = _text(ep[first_row])
    if episode_ids.dtype.kind in "iu":
        episode_ids = episode_ids.astype(np.int64)
    base = int(steps.min()) if step_base is None else int(step_base)
    _check_steps(code, steps, order, base, episode_ids, source, rows_of)
    lengths = np.bincount(code, minlength=episode_ids.shape[0]).astype(np.int64)
    pos = (steps - base).astype(np.int32 if lengths.max() < (1 << 31) else np.int64)
    return _Layout(episode_ids, lengths, first_row, code, pos)


def _check_columns(rows: Mapping, cols: dict, levels, source: str, available) -> None:
    """Every needed column is there, with one value per step."""
    have = list(rows if available is None else available)
    need = {"episode": cols["episode"], "step": cols["step"]}
    for lvl in levels:
        if lvl not in LEVEL_COLUMNS:
            raise ValueError(f"unknown level {lvl!r}; expected some of {list(LEVEL_COLUMNS)}")
        need[LEVEL_COLUMNS[lvl]] = cols[LEVEL_COLUMNS[lvl]]
    for logical, actual in need.items():
        if actual not in rows:  # None (an unmapped column) included
            skip = "pass --level to skip a level or " if logical.startswith("error_") else ""
            raise ValueError(
                f"{source}: column '{actual}' ({logical}) not found; columns are {have}; "
                f"{skip}map it with --column {logical}=NAME"
            )
    n = len(rows[cols["episode"]])
    for name in rows:
        if len(rows[name]) != n:
            raise ValueError(
                f"{source}: column '{name}' has {len(rows[name])} values, "
                f"'{cols['episode']}' has {n}; every column needs one value per step"
            )
    if n == 0:
        raise ValueError(f"{source}: the log has no rows (no steps)")


def _check_steps(code, steps, order, base: int, episode_ids, source: str, rows_of) -> None:
    """Every episode runs ``base, base+1, ...`` without gaps or repeats."""
    c_s, s_s = (code, steps) if order is None else (code[order], steps[order])
    row_of = (lambda i: i) if order is None else (lambda i: int(order[i]))  # noqa: E731
    starts = np.r_[0, np.flatnonzero(np.diff(c_s)) + 1]
    bad = np.flatnonzero(s_s[starts] != base)
    if bad.size:
        j = row_of(int(starts[bad[0]]))
        eid = episode_ids[int(c_s[starts[bad[0]]])]
        raise ValueError(
            f"{source}: episode {_py(eid)!r} starts at step {int(steps[j])} ({rows_of(j)}); every "
            f"episode must start at step {base}. If its id changed mid-episode, the steps of one "
            "episode were split across ids; if rows were lost, steps are missing"
        )
    same, d = c_s[1:] == c_s[:-1], np.diff(s_s)
    viol = np.flatnonzero(same & (d <= 0))  # repeats and reversals first, then gaps
    if not viol.size:
        viol = np.flatnonzero(same & (d != 1))
    if viol.size:
        v = int(viol[0])
        sp, sc = int(s_s[v]), int(s_s[v + 1])
        at_prev, at = rows_of(row_of(v)), rows_of(row_of(v + 1))
        if sc == sp:
            what = f"step {sc} is duplicated ({at_prev} and {at})"
        elif sc < sp:
            what = f"step {sc} ({at}) comes after step {sp} ({at_prev}): out of order"
        else:
            what = f"steps {sp} -> {sc} ({at_prev} -> {at}): missing steps"
        raise ValueError(f"{source}: episode {_py(episode_ids[int(c_s[v])])!r}: {what}")


def _context(raw, name: str, key: str, layout: _Layout, source: str, notes) -> np.ndarray:
    """A context column: ``[E]`` when constant within every episode, else ``[E, T]``
    (-1 / empty / None on padding); the horizon must be constant."""
    raw = _as_column(raw)
    _note_mixed(raw, name, notes)
    vals = _maybe_numeric(raw)
    cmp = _codes(vals) if vals.dtype == object else vals  # typed keys of JSON values
    differs = cmp != cmp[layout.first_row][layout.code]
    if not differs.any():
        return _text(vals[layout.first_row])
    if key == "horizon":
        i = int(layout.code[np.flatnonzero(differs)[0]])
        raise ValueError(
            f"{source}: column '{name}' (horizon) changes within episode "
            f"{_py(layout.episode_ids[i])!r}; the horizon is a property of the episode"
        )
    return _text(layout.grid(vals, fill=-1))


def read_log(
    path,
    *,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    format: str | None = None,
    step_base: int | None = None,
) -> EpisodeTable:
    """:func:`~recapa_jax.metrics.io.readers.read_columns` (``format``) then
    :func:`steps_to_episodes` (the other arguments): an OSError when the file cannot be
    read, a ValueError (:class:`~.readers.LogFormatError` for its syntax) for what they reject.
    """
    path = os.fspath(path)
    wanted = {v for v in _resolve_columns(columns).values() if v is not None}
    log = read_columns(path, wanted, format)
    if log.lines.size == 0:
        raise ValueError(f"{path}: the log has no rows (no steps)")
    return steps_to_episodes(
        log.columns,
        columns=columns,
        levels=levels,
        step_base=step_base,
        source=path,
        row_numbers=log.lines,
        available=log.names,
    )
