"""JSONL and CSV step logs into NumPy columns, through the standard ``json`` and ``csv``
modules.

A log is read in blocks of whole lines (about 4 MB). JSONL: the non-blank lines of a
block, when each is one object ``{...}``, are parsed by one ``json.loads`` call (as
one JSON array); a block that fails (a malformed line, a line that is not an object,
a missing or extra column) is parsed again line by line, which names the line. CSV:
a block without quotes is split with ``bytes.split``; from the first quote on, the
:mod:`csv` module reads the rest (quoted fields may span lines). Each batch of
values becomes one typed NumPy array, so memory stays proportional to the wanted
columns (a few bytes per value), not to the text.

Columns come back as ``int64`` (every value an integer written canonically:
no sign other than ``-``, no leading zeros), ``float64`` or ``bool`` (JSON
numbers and literals), ``S`` (UTF-8 text; CSV fields that are not canonical
integers, JSON strings) or ``object`` (a JSON column whose values mix types,
e.g. ``1`` and ``"1"``, kept as distinct Python values).

A UTF-8 byte-order mark at the start of a file is skipped.
"""

from __future__ import annotations

import contextlib
import csv
import gc
import io
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import compress, repeat
from operator import itemgetter

import numpy as np

__all__ = ["LogColumns", "LogFormatError", "read_columns"]

_CHUNK_BYTES = 4 << 20
_BATCH_ROWS = 200_000  # rows per typed batch on the line-by-line paths
_BOM = b"\xef\xbb\xbf"
_BLANK = b" \t\r"  # stripped around every CSV field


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


class _Blocks:
    """Blocks of a binary file, each ending at a newline (or at the end of the file).

    Iterating yields ``(block, n_lines_before)``. ``pending()`` returns the bytes read
    ahead but not yet yielded (for a switch to a line-by-line reader).
    """

    def __init__(self, fh, size: int, skip_bom: bool):
        self.fh, self.size, self.skip_bom = fh, size, skip_bom
        self.rest = b""

    def pending(self) -> bytes:
        out, self.rest = self.rest, b""
        return out

    def __iter__(self) -> Iterator[tuple[bytes, int]]:
        lines_before = 0
        first = True
        while True:
            data = self.fh.read(self.size)
            if first and self.skip_bom and data.startswith(_BOM):
                data = data[len(_BOM) :]
            first = False
            if not data:
                if self.rest:
                    yield self.pending(), lines_before
                return
            data = self.rest + data
            cut = data.rfind(b"\n")
            if cut < 0:
                self.rest = data
                continue
            block, self.rest = data[: cut + 1], data[cut + 1 :]
            yield block, lines_before
            lines_before += block.count(b"\n")


def _check_utf8(block: bytes, path: str, lines_before: int) -> None:
    if block.isascii():
        return
    try:
        block.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = lines_before + block.count(b"\n", 0, exc.start) + 1
        raise LogFormatError(f"{path}: line {line} is not valid UTF-8 text") from None


@contextlib.contextmanager
def _no_gc():
    """The cyclic garbage collector off while parsed values (no cycles) pile up: it
    would scan every dict of a block many times over."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _lines(block: bytes) -> list[bytes]:
    """The lines of a block (without their newlines)."""
    out = block.split(b"\n")
    if out and not out[-1]:
        out.pop()
    return out


_DIGIT = np.zeros(256, dtype=bool)
_DIGIT[48:58] = True


def _canonical_ints(text: np.ndarray) -> np.ndarray | None:
    """``int64`` values of an ``S`` array if every entry is a canonical integer, else None.

    Canonical: optional ``-``, then ``0`` or digits without a leading zero (so the
    text can be recovered exactly), at most 18 digits.
    """
    n = text.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    w = text.dtype.itemsize
    mat = np.ascontiguousarray(text).view(np.uint8).reshape(n, w)
    length = (mat != 0).sum(axis=1)
    neg = mat[:, 0] == ord("-")
    nd = length - neg
    if nd.min() < 1 or nd.max() > 18:
        return None
    cols = np.arange(w)
    region = (cols[None, :] >= neg[:, None]) & (cols[None, :] < length[:, None])
    if not np.all(_DIGIT[mat] | ~region):
        return None
    lead = mat[np.arange(n), neg.astype(np.int64)]
    if np.any((lead == ord("0")) & (nd > 1)) or np.any(neg & (lead == ord("0"))):
        return None
    val = np.zeros(n, dtype=np.int64)
    for j in range(w):
        inside = region[:, j]
        if inside.any():
            val = np.where(inside, val * 10 + (mat[:, j].astype(np.int64) - 48), val)
    return np.where(neg, -val, val)


def _text_array(values: list[bytes]) -> np.ndarray:
    """Byte strings as an ``S`` array (``np.fromiter`` given the width is the fast way)."""
    width = max(1, max(map(len, values), default=1))
    return np.fromiter(values, f"S{width}", len(values))


def _text_or_ints(text: np.ndarray) -> np.ndarray:
    ints = _canonical_ints(text)
    return text if ints is None else ints


class _Column:
    """Typed batches of one column, merged at the end."""

    def __init__(self, json_source: bool):
        self.parts: list[np.ndarray] = []
        self.json = json_source

    def add(self, arr: np.ndarray) -> None:
        if arr.dtype.kind in "iu":
            arr = _downcast(arr)
        self.parts.append(arr)

    def finish(self) -> np.ndarray:
        parts = self.parts
        self.parts = []
        if not parts:
            return np.zeros(0, dtype=np.int64)
        kinds = {p.dtype.kind for p in parts}
        if kinds <= {"i", "u"} or kinds == {"b"} or kinds == {"S"}:
            return np.concatenate(parts)
        if kinds <= {"i", "u", "f"}:
            return np.concatenate([p.astype(np.float64) for p in parts])
        if not self.json and kinds <= {"i", "u", "S"}:
            return np.concatenate([p if p.dtype.kind == "S" else _int_text(p) for p in parts])
        out = np.empty(sum(p.size for p in parts), dtype=object)
        pos = 0
        for p in parts:
            out[pos : pos + p.size] = _python_values(p)
            pos += p.size
        return out


def _downcast(arr: np.ndarray) -> np.ndarray:
    if arr.size == 0:
        return arr.astype(np.int64)
    lo, hi = int(arr.min()), int(arr.max())
    for dt in (np.int8, np.int16, np.int32):
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return arr.astype(dt)
    return arr.astype(np.int64)


def _int_text(arr: np.ndarray) -> np.ndarray:
    w = max(1, max(len(str(int(arr.min(initial=0)))), len(str(int(arr.max(initial=0))))))
    return arr.astype(f"S{w}")


def _python_values(arr: np.ndarray) -> list:
    if arr.dtype.kind == "S":
        return [b.decode("utf-8") for b in arr.tolist()]
    return arr.tolist()


def _typed_python(values) -> np.ndarray:
    """A batch of Python values (one column of parsed JSON) as a typed array."""
    n = len(values)
    types = set(map(type, values))
    if types <= {str}:
        if not n:
            return np.zeros(0, "S1")
        try:
            return np.array(values, dtype="S")
        except UnicodeEncodeError:
            return np.char.encode(np.array(values, dtype=str), "utf-8")
    if types == {bool}:
        return np.array(values, dtype=bool)
    if types <= {int}:
        try:
            return np.array(values, dtype=np.int64)
        except OverflowError:
            pass
    elif types <= {int, float}:
        return np.array(values, dtype=np.float64)
    out = np.empty(n, dtype=object)
    out[:] = list(values)
    return out


# ----------------------------------------------------------------------------- CSV


def _csv_header(fh, path: str, delimiter: str) -> list[str]:
    raw = fh.readline()
    if raw.startswith(_BOM):
        raw = raw[len(_BOM) :]
    if not raw.strip():
        raise LogFormatError(f"{path}: the log is empty (no header, no rows)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise LogFormatError(f"{path}: line 1 (the header) is not valid UTF-8 text") from None
    return [h.strip() for h in next(csv.reader([text], delimiter=delimiter))]


def _read_csv(path: str, wanted: set, delimiter: str) -> LogColumns:
    with open(path, "rb") as fh:
        header = _csv_header(fh, path, delimiter)
        seen: dict = {}
        for i, h in enumerate(header):
            if h in wanted and h in seen:
                raise LogFormatError(f"{path}: column '{h}' appears twice in the header")
            seen[h] = i
        idx = {h: i for h, i in seen.items() if h in wanted}
        cols = {h: _Column(json_source=False) for h in idx}
        lines: list[np.ndarray] = []
        blocks = _Blocks(fh, _CHUNK_BYTES, skip_bom=False)
        for block, before in blocks:
            first_line = before + 2  # the header is line 1
            _check_utf8(block, path, first_line - 1)
            if b'"' in block:  # quoting: the csv module from here on (fields may span lines)
                head = block + blocks.pending()
                _csv_slow(path, head, fh, first_line, idx, len(header), delimiter, cols, lines)
                break
            _csv_plain(path, block, first_line, idx, len(header), delimiter.encode(), cols, lines)
    return LogColumns({h: c.finish() for h, c in cols.items()}, _concat_lines(lines), list(header))


def _csv_plain(path, block, first_line, idx, ncol, delim, cols, lines) -> None:
    """Split a block without quotes; lines of blanks and delimiters only are skipped."""
    rows = _lines(block)
    spaced = any(c in block for c in (b" ", b"\t", b"\r"))
    if spaced or b"\n\n" in block or b"\n" + delim in block or block.startswith((b"\n", delim)):
        stripped = map(bytes.strip, rows, repeat(delim + _BLANK))
        keep = np.fromiter(map(bool, stripped), bool, len(rows))
        rows = list(map(bytes.strip, compress(rows, keep), repeat(_BLANK)))
        lineno = first_line + np.flatnonzero(keep)
    else:  # the usual case: no blank line, no blank to strip
        lineno = first_line + np.arange(len(rows))
    nfields = np.fromiter(map(bytes.count, rows, repeat(delim)), np.int64, len(rows)) + 1
    bad = np.flatnonzero(nfields != ncol)
    if bad.size:
        j = int(bad[0])
        raise LogFormatError(
            f"{path}: line {int(lineno[j])} has {int(nfields[j])} fields; the header has {ncol}"
        )
    fields = delim.join(rows).split(delim)
    for h, c in idx.items():
        arr = _text_array(fields[c::ncol])
        cols[h].add(_text_or_ints(np.char.strip(arr, _BLANK) if spaced else arr))
    lines.append(lineno)


def _text_stream(block: bytes, fh) -> Iterator[str]:
    """Decoded lines of ``block`` and then of the rest of the binary file ``fh``."""
    wrapper = io.TextIOWrapper(io.BufferedReader(_Prepend(block, fh)), encoding="utf-8", newline="")
    yield from wrapper


class _Prepend(io.RawIOBase):
    """A raw stream reading ``head`` and then ``fh``."""

    def __init__(self, head: bytes, fh):
        self._head = memoryview(head)
        self._fh = fh

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        if self._head.nbytes:
            n = min(len(b), self._head.nbytes)
            b[:n] = self._head[:n]
            self._head = self._head[n:]
            return n
        data = self._fh.read(len(b))
        b[: len(data)] = data
        return len(data)


def _csv_slow(path, block, fh, first_line, idx, ncol, delimiter, cols, lines) -> None:
    reader = csv.reader(_text_stream(block, fh), delimiter=delimiter)
    batch: dict = {h: [] for h in idx}
    nums: list[int] = []
    try:
        for rec in reader:
            lineno = first_line + reader.line_num - 1
            if not rec or all(not f.strip() for f in rec):
                continue
            if len(rec) != ncol:
                raise LogFormatError(
                    f"{path}: line {lineno} has {len(rec)} fields; the header has {ncol}"
                )
            for h, i in idx.items():
                batch[h].append(rec[i].strip())
            nums.append(lineno)
            if len(nums) >= _BATCH_ROWS:
                _flush_text(batch, nums, cols, lines)
    except UnicodeDecodeError:
        raise LogFormatError(f"{path}: text after line {first_line} is not valid UTF-8") from None
    except csv.Error as exc:
        raise LogFormatError(f"{path}: line {first_line + reader.line_num - 1}: {exc}") from None
    _flush_text(batch, nums, cols, lines)


def _flush_text(batch, nums, cols, lines) -> None:
    if not nums:
        return
    for h, vals in batch.items():
        arr = np.char.encode(np.array(vals, dtype=str), "utf-8")
        cols[h].add(_text_or_ints(arr))
        vals.clear()
    lines.append(np.asarray(nums, dtype=np.int64))
    nums.clear()


def _concat_lines(lines: list) -> np.ndarray:
    return np.concatenate(lines).astype(np.int64) if lines else np.zeros(0, dtype=np.int64)


# ----------------------------------------------------------------------------- JSONL


def _read_jsonl(path: str, wanted: set) -> LogColumns:
    state = {"names": [], "present": None}
    cols: dict = {}
    lines: list[np.ndarray] = []
    with open(path, "rb") as fh, _no_gc():
        for block, before in _Blocks(fh, _CHUNK_BYTES, skip_bom=True):
            _check_utf8(block, path, before)
            if not _jsonl_fast(block, before + 1, wanted, cols, lines, state):
                _jsonl_slow(path, block, before + 1, wanted, cols, lines, state)
    return LogColumns(
        {h: c.finish() for h, c in cols.items()}, _concat_lines(lines), state["names"]
    )


def _jsonl_fast(block, first_line, wanted, cols, lines, state) -> bool:
    """Parse a block with one ``json.loads`` call; False (nothing added) = use the slow
    path: a line that is not one object, a malformed line, a missing or extra column."""
    texts = _lines(block)
    n = len(texts)
    if (
        block.startswith(b"{")
        and block.endswith((b"}\n", b"}"))
        and (block.count(b"}\n{") == n - 1)
    ):  # the usual case: every line is "{...}"
        keep = np.ones(n, dtype=bool)
    else:
        raw = list(map(bytes.strip, texts))
        keep = np.fromiter(map(bool, raw), bool, n)
        texts = list(compress(raw, keep))
        heads = sum(map(bytes.startswith, texts, repeat(b"{")))
        if heads + sum(map(bytes.endswith, texts, repeat(b"}"))) != 2 * len(texts):
            return False
    if not texts:
        return True
    try:
        objs = json.loads(b"[" + b",".join(texts) + b"]")
    except json.JSONDecodeError:
        return False
    if len(objs) != len(texts) or set(map(type, objs)) != {dict}:
        return False
    if not state["names"]:
        state["names"] = list(objs[0])
    present = state["present"]
    if present is None:
        present = [k for k in objs[0] if k in wanted]
    for key in wanted.difference(present):
        if any(map(dict.__contains__, objs, repeat(key))):
            return False
    if present:
        try:
            values = list(map(itemgetter(*present), objs))
        except KeyError:
            return False
        columns = zip(*values, strict=True) if len(present) > 1 else [values]
        parsed = [_typed_python(v) for v in columns]
        for key, arr in zip(present, parsed, strict=True):
            cols.setdefault(key, _Column(json_source=True)).add(arr)
    state["present"] = present
    lines.append(first_line + np.flatnonzero(keep))
    return True


def _jsonl_slow(path, block, first_line, wanted, cols, lines, state) -> None:
    batch: dict = {}
    nums: list[int] = []
    present = state["present"]
    for i, raw in enumerate(block.split(b"\n")):
        lineno = first_line + i
        text = raw.strip()
        if not text:
            continue
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise LogFormatError(f"{path}: line {lineno} is not valid JSON ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise LogFormatError(f"{path}: line {lineno} is not a JSON object (one step per line)")
        if present is None:
            present = [k for k in obj if k in wanted]
            state["present"] = present
            if not state["names"]:
                state["names"] = list(obj)
        for key in obj:
            if key in wanted and key not in present:
                raise LogFormatError(
                    f"{path}: line {lineno} has column '{key}' that earlier lines lack"
                )
        for key in present:
            if key not in obj:
                raise LogFormatError(f"{path}: line {lineno} lacks column '{key}'")
            batch.setdefault(key, []).append(obj[key])
        nums.append(lineno)
        if len(nums) >= _BATCH_ROWS:
            _flush_python(batch, nums, cols, lines)
    _flush_python(batch, nums, cols, lines)


def _flush_python(batch, nums, cols, lines) -> None:
    if not nums:
        return
    for key, vals in batch.items():
        cols.setdefault(key, _Column(json_source=True)).add(_typed_python(vals))
        vals.clear()
    lines.append(np.asarray(nums, dtype=np.int64))
    nums.clear()


# ----------------------------------------------------------------------------- entry


FORMATS = {".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl", ".csv": "csv", ".tsv": "tsv"}


def read_columns(path, wanted, fmt: str | None = None) -> LogColumns:
    """Read the wanted columns of a step log.

    Args:
      path: ``.jsonl`` / ``.ndjson`` / ``.json`` (one JSON object per line) or
        ``.csv`` / ``.tsv`` (header row).
      wanted: column names to keep (others are skipped).
      fmt: ``"jsonl"``, ``"csv"`` or ``"tsv"`` to override the extension.

    Returns:
      :class:`LogColumns`.

    Raises:
      FileNotFoundError, IsADirectoryError, PermissionError, OSError: the file
        cannot be read.
      LogFormatError: unknown format, malformed lines (the line is named).
    """
    path = os.fspath(path)
    if fmt is None:
        ext = os.path.splitext(path)[1].lower()
        fmt = FORMATS.get(ext)
        if fmt is None:
            raise LogFormatError(
                f"{path}: cannot tell the format from extension '{ext}'; use .jsonl or .csv "
                "(or pass format=)"
            )
    wanted = set(wanted)
    if fmt == "jsonl":
        return _read_jsonl(path, wanted)
    if fmt in ("csv", "tsv"):
        return _read_csv(path, wanted, "," if fmt == "csv" else "\t")
    raise LogFormatError(f"unknown log format {fmt!r}; expected 'jsonl', 'csv' or 'tsv'")
