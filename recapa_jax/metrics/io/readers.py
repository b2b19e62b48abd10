"""JSONL and CSV step logs straight into NumPy columns, through pyarrow's readers.

A log is read in blocks of whole lines (about 4 MB) by ``pyarrow.json`` / ``pyarrow.csv``;
a block pyarrow cannot read as a plain block is read again line by line, which also names
the line of an error; from a CSV block with a quote on, the :mod:`csv` module reads to the
end of the file. Memory stays proportional to the wanted columns, not to the text.

Columns come back as ``int64`` (every value an integer written canonically: no sign
other than ``-``, no leading zeros; stored in the smallest integer type that holds
it), ``float64`` or ``bool`` (JSON numbers and literals), ``S`` (UTF-8 text; CSV
fields that are not canonical integers, JSON strings) or ``object`` (a JSON column
whose values mix types, e.g. ``1`` and ``"1"``, kept as distinct Python values).
Blank lines (and CSV lines of blanks and delimiters only) are skipped; spaces, tabs
and carriage returns around a CSV field are stripped. A UTF-8 byte-order mark at the
start of a file is skipped.
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.json as pa_json

__all__ = ["LogColumns", "LogFormatError", "read_columns"]

_CHUNK_BYTES = 4 << 20
_BATCH_ROWS = 200_000  # rows per typed batch of a quoted CSV (read to the end of the file)
_BOM = b"\xef\xbb\xbf"
_BLANK = " \t\r"  # stripped around every CSV field
_CANONICAL_INT = r"^(?:0|-?[1-9][0-9]{0,17})$"
_SCALARS = (pa.int64(), pa.float64(), pa.bool_(), pa.string())


class LogFormatError(ValueError):
    """The log file is malformed (the message names the file and the line)."""


@dataclass
class LogColumns:
    """Wanted columns of a log.

    Attributes:
      columns: name -> ``[N]`` array (see the module docstring for the dtypes).
      lines: ``[N]`` int64 line number of each row in the file (1-based).
      names: every column name of the source (CSV header / keys of the first JSON line).
    """

    columns: dict
    lines: np.ndarray
    names: list


class _Columns:
    """Typed batches of the wanted columns and their line numbers, merged at the end, with
    the source's column ``names`` and (JSON) the wanted columns ``present`` in its rows."""

    def __init__(self, json_source: bool, names: list, wanted=()):
        self.parts: dict[str, list[np.ndarray]] = {name: [] for name in wanted}
        self.lines: list[np.ndarray] = []
        self.json, self.names, self.present = json_source, names, None

    def add(self, values: dict, lines, typed=None) -> None:
        """One batch: name -> array, or with ``typed`` name -> list of values read one by one."""
        if typed is not None and not len(lines):
            return
        for name, arr in values.items():
            self.parts.setdefault(name, []).append(_downcast(arr if typed is None else typed(arr)))
        self.lines.append(np.asarray(lines, dtype=np.int64))

    def finish(self) -> LogColumns:
        lines = np.concatenate(self.lines) if self.lines else np.zeros(0, np.int64)
        return LogColumns({k: self._merge(p) for k, p in self.parts.items()}, lines, self.names)

    def _merge(self, parts: list[np.ndarray]) -> np.ndarray:
        if not parts:
            return np.zeros(0, dtype=np.int64)
        kinds = {p.dtype.kind for p in parts}
        if kinds <= {"i", "u", "f"} or kinds == {"b"} or kinds == {"S"}:  # NumPy promotes
            return np.concatenate(parts)
        if not self.json and kinds <= {"i", "u", "S"}:  # CSV: integers back to their text
            return np.concatenate([p if p.dtype.kind == "S" else _int_text(p) for p in parts])
        values = (v.decode() if p.dtype.kind == "S" else v for p in parts for v in p.tolist())
        return np.fromiter(values, dtype=object)


def _downcast(arr: np.ndarray) -> np.ndarray:
    if arr.dtype.kind not in "iu":
        return arr
    if arr.size == 0:
        return arr.astype(np.int64)
    # the smallest signed type holding both the minimum and -(maximum + 1)
    return arr.astype(np.min_scalar_type(min(int(arr.min()), -int(arr.max()) - 1)))


def _int_text(arr: np.ndarray) -> np.ndarray:
    w = max(len(str(int(arr.min(initial=0)))), len(str(int(arr.max(initial=0)))))
    return arr.astype(f"S{w}")


def _utf8_bytes(values: list[str]) -> np.ndarray:
    """Python strings as an ``S`` array of their UTF-8 bytes (none: ``S1``)."""
    return np.char.encode(np.array(values, dtype=str), "utf-8")


def _typed_python(values: list) -> np.ndarray:
    """A batch of Python values (one column, line-by-line path) as a typed array."""
    types = {type(v) for v in values}
    if types <= {str}:
        return _utf8_bytes(values)
    if types == {bool}:
        return np.array(values, dtype=bool)
    if types <= {int}:
        try:
            return np.array(values, dtype=np.int64)
        except OverflowError:
            pass
    elif types <= {int, float}:
        return np.array(values, dtype=np.float64)
    return np.fromiter(values, dtype=object)


def _arrow_values(col: pa.ChunkedArray) -> np.ndarray:
    """A pyarrow column of int64 / float64 / bool / string as a NumPy array."""
    if col.type == pa.string():
        enc = pc.dictionary_encode(col.combine_chunks())  # text: each distinct value once
        return _utf8_bytes(enc.dictionary.to_pylist())[enc.indices.to_numpy()]
    return col.to_numpy()


def _blocks(fh, path: str, first_line: int = 1):
    """``(block, its first line number, lines in it, its file offset)``: blocks of whole
    lines from ``fh``'s position to the end of the file, each checked to be UTF-8 text."""
    offset, rest, eof = fh.tell(), b"", False
    while not eof:
        data = fh.read(_CHUNK_BYTES)
        data, eof = rest + data, not data
        cut = len(data) if eof else data.rfind(b"\n") + 1  # the last line may lack its "\n"
        block, rest = data[:cut], data[cut:]
        if not block:
            continue
        if not block.isascii():
            try:
                block.decode("utf-8")
            except UnicodeDecodeError as exc:
                line = first_line + block.count(b"\n", 0, exc.start)
                raise LogFormatError(f"{path}: line {line} is not valid UTF-8 text") from None
        n = block.count(b"\n") + eof
        yield block, first_line, n, offset
        first_line, offset = first_line + n, offset + len(block)


# ----------------------------------------------------------------------------- CSV


def _read_csv(path: str, wanted: set, delimiter: str) -> LogColumns:
    with open(path, "rb") as fh:
        raw = fh.readline().removeprefix(_BOM)
        if not raw.strip():
            raise LogFormatError(f"{path}: the log is empty (no header, no rows)")
        try:
            header = [h.strip() for h in next(csv.reader([raw.decode()], delimiter=delimiter))]
        except UnicodeDecodeError:
            raise LogFormatError(f"{path}: line 1 (the header) is not valid UTF-8 text") from None
        except csv.Error as exc:  # e.g. lines ended by a bare carriage return
            raise LogFormatError(f"{path}: line 1 (the header): {exc}") from None
        if dup := [h for i, h in enumerate(header) if h in wanted and h in header[:i]]:
            raise LogFormatError(f"{path}: column '{dup[0]}' appears twice in the header")
        idx, ncol = {h: i for i, h in enumerate(header) if h in wanted}, len(header)
        out = _Columns(json_source=False, names=header, wanted=idx)
        for block, first, n_lines, offset in _blocks(fh, path, first_line=2):
            if b'"' in block:  # quoting: the csv module to the end (fields may span lines)
                fh.seek(offset)
                text = io.TextIOWrapper(fh, encoding="utf-8", newline="")
                _csv_slow(path, _csv_records(path, text, first, delimiter), idx, ncol, out)
                break
            if not _csv_fast(block, first, n_lines, idx, ncol, delimiter, out):
                lines = enumerate(block.decode("utf-8").split("\n"), first)
                records = ((n, [f.strip(_BLANK) for f in t.split(delimiter)]) for n, t in lines)
                _csv_slow(path, records, idx, ncol, out)
    return out.finish()


def _csv_fast(block: bytes, first_line: int, n_lines: int, idx: dict, ncol: int, delimiter, out):
    """Read a block without quotes with pyarrow; False (nothing added) = read it line by
    line: a ragged or blank line, a line whose first field is blank."""
    names = [f"c{i}" for i in range(ncol)]
    try:
        table = pa_csv.read_csv(
            pa.py_buffer(block),
            read_options=pa_csv.ReadOptions(column_names=names),
            parse_options=pa_csv.ParseOptions(
                delimiter=delimiter, quote_char=False, ignore_empty_lines=False
            ),
            convert_options=pa_csv.ConvertOptions(
                include_columns=sorted({names[0], *(names[i] for i in idx.values())}),
                column_types={n: pa.string() for n in names},
                strings_can_be_null=False,
            ),
        )
    except pa.ArrowInvalid:
        return False
    if table.num_rows != n_lines:  # a bare carriage return ends a row for pyarrow
        return False
    trim = any(c in block for c in (b" ", b"\t", b"\r"))  # else nothing to strip
    fields = {n: pc.utf8_trim(table[n], _BLANK) if trim else table[n] for n in table.column_names}
    if pc.any(pc.equal(fields[names[0]], "")).as_py():  # a blank line, maybe
        return False
    values = {h: _csv_values(fields[names[i]]) for h, i in idx.items()}
    out.add(values, first_line + np.arange(table.num_rows))
    return True


def _csv_values(col: pa.ChunkedArray | list) -> np.ndarray:
    """A CSV column (pyarrow or a list of fields): int64 when every field is a canonical
    integer, else ``S`` text."""
    if isinstance(col, list):
        col = pa.chunked_array([col], pa.string())
    if pc.all(pc.match_substring_regex(col, _CANONICAL_INT), min_count=0).as_py():
        return col.cast(pa.int64()).to_numpy()
    return _arrow_values(col)


def _csv_records(path: str, text, first_line: int, delimiter: str):
    """``(line, stripped fields)`` of each record the csv module reads from ``text``."""
    reader = csv.reader(text, delimiter=delimiter)
    try:
        for rec in reader:
            yield first_line + reader.line_num - 1, [f.strip() for f in rec]
    except UnicodeDecodeError:
        raise LogFormatError(f"{path}: text after line {first_line} is not valid UTF-8") from None
    except csv.Error as exc:
        raise LogFormatError(f"{path}: line {first_line + reader.line_num - 1}: {exc}") from None


def _csv_slow(path: str, records, idx: dict, ncol: int, out) -> None:
    """Rows ``(line, stripped fields)`` one by one: blank rows skipped, ragged ones named;
    typed in batches of :data:`_BATCH_ROWS`."""
    batch, lines = {h: [] for h in idx}, []
    for lineno, rec in records:
        if not any(rec):
            continue
        if len(rec) != ncol:
            raise LogFormatError(
                f"{path}: line {lineno} has {len(rec)} fields; the header has {ncol}"
            )
        for h, i in idx.items():
            batch[h].append(rec[i])
        lines.append(lineno)
        if len(lines) >= _BATCH_ROWS:
            out.add(batch, lines, _csv_values)
            batch, lines = {h: [] for h in idx}, []
    out.add(batch, lines, _csv_values)


# ----------------------------------------------------------------------------- JSONL


def _read_jsonl(path: str, wanted: set) -> LogColumns:
    out = _Columns(json_source=True, names=[])
    with open(path, "rb") as fh:
        if fh.read(len(_BOM)) != _BOM:
            fh.seek(0)
        for block, first, n_lines, _ in _blocks(fh, path):
            if not _jsonl_fast(block, first, n_lines, wanted, out):
                _jsonl_slow(path, block, first, wanted, out)
    return out.finish()


def _jsonl_fast(block: bytes, first_line: int, n_lines: int, wanted: set, out) -> bool:
    """Read a block with pyarrow; False (nothing added) = use the json module: a line
    that is not one object, a malformed line, a missing, extra or null value, a column
    of mixed or nested values."""
    try:
        table = pa_json.read_json(pa.py_buffer(block))
    except pa.ArrowInvalid:
        return False
    rows = np.arange(table.num_rows)
    if table.num_rows != n_lines:  # blank lines (usually none): the other lines are the rows
        lines = block.split(b"\n")
        rows = np.array([i for i, t in enumerate(lines) if t.strip(_BLANK.encode())], np.int64)
        if rows.size != table.num_rows:
            return False
    present = [k for k in table.column_names if k in wanted]
    if out.present is not None and set(present) != set(out.present):
        return False
    if any(table[k].null_count or table[k].type not in _SCALARS for k in present):
        return False
    if rows.size:
        if not out.names:
            try:
                first = int(rows[0])
                out.names = list(json.loads(block.split(b"\n", first + 1)[first]))
            except json.JSONDecodeError:
                return False
        out.present = present
    out.add({k: _arrow_values(table[k]) for k in present}, first_line + rows)
    return True


def _jsonl_slow(path, block, first_line, wanted, out) -> None:
    batch, lines, present = {}, [], out.present
    for lineno, raw in enumerate(block.split(b"\n"), first_line):
        if not (text := raw.strip()):
            continue
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise LogFormatError(f"{path}: line {lineno} is not valid JSON ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise LogFormatError(f"{path}: line {lineno} is not a JSON object (one step per line)")
        if present is None:
            present = out.present = [k for k in obj if k in wanted]
            out.names = out.names or list(obj)
        for key in obj:
            if key in wanted and key not in present:
                raise LogFormatError(
                    f"{path}: line {lineno} has column '{key}' that earlier lines lack"
                )
        for key in present:
            if key not in obj:
                raise LogFormatError(f"{path}: line {lineno} lacks column '{key}'")
            batch.setdefault(key, []).append(obj[key])
        lines.append(lineno)
    out.add(batch, lines, _typed_python)


# ----------------------------------------------------------------------------- entry


FORMATS = {".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl", ".csv": "csv", ".tsv": "tsv"}


def read_columns(path, wanted, fmt: str | None = None) -> LogColumns:
    """Read the ``wanted`` columns (names) of a step log: ``.jsonl`` / ``.ndjson`` /
    ``.json`` (one JSON object per line) or ``.csv`` / ``.tsv`` (header row); ``fmt``
    (``"jsonl"``, ``"csv"`` or ``"tsv"``) overrides the extension.

    Raises:
      OSError: the file cannot be read.
      LogFormatError: unknown format, malformed lines (the line is named).
    """
    path, ext = os.fspath(path), os.path.splitext(path)[1].lower()
    fmt = FORMATS.get(ext) if fmt is None else fmt
    if fmt is None:
        raise LogFormatError(
            f"{path}: cannot tell the format from extension '{ext}'; use .jsonl or .csv "
            "(or pass format=)"
        )
    if fmt == "jsonl":
        return _read_jsonl(path, set(wanted))
    if fmt in ("csv", "tsv"):
        return _read_csv(path, set(wanted), "," if fmt == "csv" else "\t")
    raise LogFormatError(f"unknown log format {fmt!r}; expected 'jsonl', 'csv' or 'tsv'")
