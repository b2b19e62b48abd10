"""Step-level logs (JSONL / CSV / dict of columns) to episode arrays.

A log has one row per step. Logical columns and their default names:

==============  ==================  =========================================
logical         default column      meaning
==============  ==================  =========================================
episode         ``episode``         episode id (any label)
step            ``step``            step index; consecutive within an episode
error_action    ``error_action``    action-level error flag (0/1, true/false)
error_subgoal   ``error_subgoal``   subgoal-level error flag
subgoal         ``subgoal_id``      optional: subgoal id of the step
horizon         ``horizon``         optional: task horizon (per episode)
category        ``family``          optional: task family / scene category
injected        ``injected``        optional: the step carries an injected error
==============  ==================  =========================================

Map other names with ``columns={"episode": "traj_id", ...}`` (CLI:
``--column episode=traj_id``); map an optional column to ``None`` to ignore it.
Rows of different episodes may interleave (vectorised rollouts log step-major);
within an episode, steps must run ``base, base+1, ...`` without gaps or
repeats, where ``base`` is the smallest step in the log (0 or 1 usually) -- an
episode starting elsewhere is reported as an id that changed mid-episode.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "DEFAULT_COLUMNS",
    "LEVEL_COLUMNS",
    "EpisodeTable",
    "read_log",
    "steps_to_episodes",
]

DEFAULT_COLUMNS = {
    "episode": "episode",
    "step": "step",
    "error_action": "error_action",
    "error_subgoal": "error_subgoal",
    "subgoal": "subgoal_id",
    "horizon": "horizon",
    "category": "family",
    "injected": "injected",
}
LEVEL_COLUMNS = {"action": "error_action", "subgoal": "error_subgoal"}
_OPTIONAL = ("subgoal", "horizon", "category", "injected")
_TRUE = {"1", "true", "t", "yes", "y", "1.0"}
_FALSE = {"0", "false", "f", "no", "n", "0.0"}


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

    def subset(self, idx) -> EpisodeTable:
        """Episodes ``idx`` (indices or a boolean ``[E]`` mask), same padding."""
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        return EpisodeTable(
            episode_ids=self.episode_ids[idx],
            lengths=self.lengths[idx],
            errors={k: v[idx] for k, v in self.errors.items()},
            context={k: v[idx] for k, v in self.context.items()},
            injected=None if self.injected is None else self.injected[idx],
            source=self.source,
            notes=list(self.notes),
        )


def _py(x):
    """A NumPy scalar as a plain Python value (for readable messages)."""
    return x.item() if hasattr(x, "item") else x


def _resolve_columns(columns: Mapping | None) -> dict:
    cols = dict(DEFAULT_COLUMNS)
    if columns:
        for k, v in columns.items():
            if k not in DEFAULT_COLUMNS:
                raise ValueError(
                    f"unknown logical column {k!r}; expected one of {list(DEFAULT_COLUMNS)}"
                )
            cols[k] = v
    return cols


def _parse_flag(values, name: str, rows) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype == bool:
        return arr
    if np.issubdtype(arr.dtype, np.number):
        ok = (arr == 0) | (arr == 1)
        if not ok.all():
            j = int(np.flatnonzero(~ok)[0])
            raise ValueError(
                f"column '{name}' {rows(j)} has value {_py(arr[j])!r}; expected 0/1 or true/false"
            )
        return arr.astype(bool)
    out = np.empty(arr.shape[0], dtype=bool)
    for j, v in enumerate(arr.tolist()):
        if isinstance(v, bool):
            out[j] = v
            continue
        if isinstance(v, (int, float)) and v in (0, 1):
            out[j] = bool(v)
            continue
        s = str(v).strip().lower()
        if s in _TRUE:
            out[j] = True
        elif s in _FALSE:
            out[j] = False
        else:
            raise ValueError(
                f"column '{name}' {rows(j)} has value {v!r}; expected 0/1 or true/false"
            )
    return out


def _parse_steps(values, name: str, rows) -> np.ndarray:
    arr = np.asarray(values)
    if np.issubdtype(arr.dtype, np.integer):
        return arr.astype(np.int64)
    out = np.empty(arr.shape[0], dtype=np.int64)
    for j, v in enumerate(arr.tolist()):
        try:
            f = float(v)
        except (TypeError, ValueError):
            f = math.nan
        if isinstance(v, bool) or not math.isfinite(f) or f != int(f):
            raise ValueError(f"column '{name}' {rows(j)} has value {v!r}; expected an integer step")
        out[j] = int(f)
    return out


def _maybe_numeric(values) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype != object and not np.issubdtype(arr.dtype, np.str_):
        return arr
    try:
        f = np.array([float(v) for v in arr.tolist()], dtype=np.float64)
    except (TypeError, ValueError):
        return np.array([str(v) for v in arr.tolist()])
    if np.all(np.isfinite(f)) and np.all(f == np.round(f)):
        return f.astype(np.int64)
    return f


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
    """Turn per-step columns into padded episode arrays.

    Args:
      rows: column name -> ``[N]`` values (one entry per step), e.g. a dict of
        NumPy arrays from a rollout or the columns of a parsed log.
      columns: logical -> actual column names (see the module table).
      levels: error levels to read (``"action"``, ``"subgoal"``).
      step_base: first step of every episode (default: the smallest step in the log).
      source: name used in messages.
      row_numbers: ``[N]`` row labels used in messages (file line numbers).
      available: every column name of the source (for messages; default ``rows`` keys).

    Returns:
      :class:`EpisodeTable` with ``E`` episodes padded to ``T = max length``.

    Raises:
      ValueError: empty table, missing column, ragged columns, non-binary flags,
        steps out of order / duplicated / with gaps, an episode not starting at
        ``step_base`` (an id that changed mid-episode), or a per-episode column
        (horizon) that changes within an episode.
    """
    cols = _resolve_columns(columns)
    have = list(available) if available is not None else list(rows.keys())
    need = {"episode": cols["episode"], "step": cols["step"]}
    for lvl in levels:
        if lvl not in LEVEL_COLUMNS:
            raise ValueError(f"unknown level {lvl!r}; expected some of {list(LEVEL_COLUMNS)}")
        need[LEVEL_COLUMNS[lvl]] = cols[LEVEL_COLUMNS[lvl]]
    for logical, actual in need.items():
        if actual is None or actual not in rows:
            hint = (
                f"; pass --level to skip a level or map it with --column {logical}=NAME"
                if logical.startswith("error_")
                else f"; map it with --column {logical}=NAME"
            )
            raise ValueError(
                f"{source}: column '{actual}' ({logical}) not found; columns are {have}{hint}"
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
    rn = np.arange(n) if row_numbers is None else np.asarray(row_numbers)
    label = "line" if row_numbers is not None else "row"

    def rows_of(j):
        return f"at {label} {int(rn[j])}"

    ep_raw = np.asarray(rows[cols["episode"]])
    if ep_raw.dtype == object:
        ep_raw = np.array([str(v) for v in ep_raw.tolist()])
    if ep_raw.ndim != 1:
        raise ValueError(f"{source}: column '{cols['episode']}' must be 1-D")
    steps = _parse_steps(rows[cols["step"]], cols["step"], rows_of)
    uniq, first_idx, inv = np.unique(ep_raw, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    rank = np.empty(uniq.size, dtype=np.int64)
    rank[np.argsort(first_idx, kind="stable")] = np.arange(uniq.size)
    code = rank[inv]
    episode_ids = uniq[np.argsort(first_idx, kind="stable")]
    E = episode_ids.size
    order = np.argsort(code, kind="stable")
    c_s, s_s = code[order], steps[order]
    starts = np.r_[0, np.flatnonzero(np.diff(c_s)) + 1]
    base = int(steps.min()) if step_base is None else int(step_base)

    first_steps = s_s[starts]
    bad = np.flatnonzero(first_steps != base)
    if bad.size:
        j = order[starts[bad[0]]]
        eid = episode_ids[c_s[starts[bad[0]]]]
        raise ValueError(
            f"{source}: episode {_py(eid)!r} starts at step {int(steps[j])} ({rows_of(j)}); every "
            f"episode must start at step {base}. If its id changed mid-episode, the steps of one "
            "episode were split across ids; if rows were lost, steps are missing"
        )
    same = c_s[1:] == c_s[:-1]
    d = np.diff(s_s)
    viol = np.flatnonzero(same & (d <= 0))  # repeats and reversals first, then gaps
    if not viol.size:
        viol = np.flatnonzero(same & (d != 1))
    if viol.size:
        v = int(viol[0])
        j_prev, j = order[v], order[v + 1]
        eid = episode_ids[c_s[v]]
        sp, sc = int(s_s[v]), int(s_s[v + 1])
        if sc == sp:
            what = f"step {sc} is duplicated ({rows_of(j_prev)} and {rows_of(j)})"
        elif sc < sp:
            what = (
                f"step {sc} ({rows_of(j)}) comes after step {sp} ({rows_of(j_prev)}): out of order"
            )
        else:
            what = f"steps {sp} -> {sc} ({rows_of(j_prev)} -> {rows_of(j)}): missing steps"
        raise ValueError(f"{source}: episode {_py(eid)!r}: {what}")
    lengths = np.bincount(code, minlength=E).astype(np.int64)
    T = int(lengths.max())
    pos = steps - base

    errors = {}
    for lvl in levels:
        name = cols[LEVEL_COLUMNS[lvl]]
        flag = _parse_flag(rows[name], name, rows_of)
        m = np.zeros((E, T), dtype=bool)
        m[code, pos] = flag
        errors[lvl] = m

    context = {}
    notes = []
    for key in ("subgoal", "horizon", "category"):
        name = cols[key]
        if name is None or name not in rows:
            continue
        vals = _maybe_numeric(rows[name])
        fill = -1 if np.issubdtype(vals.dtype, np.number) else ""
        grid = np.full((E, T), fill, dtype=vals.dtype)
        grid[code, pos] = vals
        firsts = grid[:, 0]
        valid = np.arange(T)[None, :] < lengths[:, None]
        const = np.all((grid == firsts[:, None]) | ~valid, axis=1)
        if const.all():
            context[key] = firsts
        else:
            if key == "horizon":
                i = int(np.flatnonzero(~const)[0])
                raise ValueError(
                    f"{source}: column '{name}' (horizon) changes within episode "
                    f"{_py(episode_ids[i])!r}; the horizon is a property of the episode"
                )
            context[key] = grid
    injected = None
    name = cols["injected"]
    if name is not None and name in rows:
        flag = _parse_flag(rows[name], name, rows_of)
        injected = np.zeros((E, T), dtype=bool)
        injected[code, pos] = flag
    return EpisodeTable(
        episode_ids=episode_ids,
        lengths=lengths,
        errors=errors,
        context=context,
        injected=injected,
        source=source,
        notes=notes,
    )


def _read_jsonl(path: str, wanted: set) -> tuple[dict, np.ndarray, list]:
    cols: dict = {}
    names: list = []
    lines = []
    n = 0
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            text = line.strip()
            if not text:
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}: line {lineno} is not valid JSON ({exc.msg})") from None
            if not isinstance(obj, dict):
                raise ValueError(f"{path}: line {lineno} is not a JSON object (one step per line)")
            if not n:
                names = list(obj)
            for key in obj:
                if key in wanted and key not in cols:
                    if n:
                        raise ValueError(
                            f"{path}: line {lineno} has column '{key}' that earlier lines lack"
                        )
                    cols[key] = []
            for key, vals in cols.items():
                if key not in obj:
                    raise ValueError(f"{path}: line {lineno} lacks column '{key}'")
                vals.append(obj[key])
            lines.append(lineno)
            n += 1
    out = {}
    for key, vals in cols.items():
        try:
            arr = np.asarray(vals)
        except ValueError:
            arr = np.empty(len(vals), dtype=object)
            arr[:] = vals
        if arr.ndim != 1:
            arr = np.empty(len(vals), dtype=object)
            arr[:] = vals
        out[key] = arr
    return out, np.asarray(lines, dtype=np.int64), names


def _read_csv(path: str, wanted: set, delimiter: str) -> tuple[dict, np.ndarray, list]:
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh, delimiter=delimiter)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: the log is empty (no header, no rows)") from None
        header = [h.strip() for h in header]
        idx = {h: i for i, h in enumerate(header) if h in wanted}
        cols = {h: [] for h in idx}
        lines = []
        for lineno, rec in enumerate(reader, start=2):
            if not rec or all(not c.strip() for c in rec):
                continue
            if len(rec) != len(header):
                raise ValueError(
                    f"{path}: line {lineno} has {len(rec)} fields; the header has {len(header)}"
                )
            for h, i in idx.items():
                cols[h].append(rec[i].strip())
            lines.append(lineno)
    out = {h: np.asarray(v) for h, v in cols.items()}
    return out, np.asarray(lines, dtype=np.int64), header


def read_log(
    path,
    *,
    columns: Mapping | None = None,
    levels: Sequence[str] = ("action", "subgoal"),
    format: str | None = None,
    step_base: int | None = None,
) -> EpisodeTable:
    """Read a JSONL or CSV step log.

    Args:
      path: ``.jsonl`` / ``.ndjson`` / ``.json`` (one JSON object per line) or
        ``.csv`` / ``.tsv`` (header row).
      columns: logical -> actual column names (see the module table).
      levels: error levels to read.
      format: ``"jsonl"``, ``"csv"`` or ``"tsv"`` to override the extension.
      step_base: first step of every episode (default: smallest step in the log).

    Returns:
      :class:`EpisodeTable`.

    Raises:
      ValueError: unreadable or empty log, malformed rows, and everything
        :func:`steps_to_episodes` rejects.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"log file not found: {path}")
    fmt = format
    if fmt is None:
        ext = os.path.splitext(path)[1].lower()
        fmt = {
            ".jsonl": "jsonl",
            ".ndjson": "jsonl",
            ".json": "jsonl",
            ".csv": "csv",
            ".tsv": "tsv",
        }.get(ext)
        if fmt is None:
            raise ValueError(
                f"{path}: cannot tell the format from extension '{ext}'; use .jsonl or .csv "
                "(or pass format=)"
            )
    cols = _resolve_columns(columns)
    wanted = {v for v in cols.values() if v is not None}
    if fmt == "jsonl":
        data, lines, names = _read_jsonl(path, wanted)
    elif fmt in ("csv", "tsv"):
        data, lines, names = _read_csv(path, wanted, "," if fmt == "csv" else "\t")
    else:
        raise ValueError(f"unknown log format {fmt!r}; expected 'jsonl', 'csv' or 'tsv'")
    if lines.size == 0:
        raise ValueError(f"{path}: the log has no rows (no steps)")
    return steps_to_episodes(
        data,
        columns=columns,
        levels=levels,
        step_base=step_base,
        source=path,
        row_numbers=lines,
        available=names,
    )
