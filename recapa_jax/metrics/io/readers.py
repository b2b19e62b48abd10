"""JSONL and CSV step logs straight into NumPy columns.

A log is read in blocks of about 4 MB. Plain blocks (the usual case: CSV
without quoting; JSON objects of scalar values without backslash escapes and
with the same keys in the same order as the first line) are split into fields
with vectorised byte operations, and each wanted column becomes a typed NumPy
array without a Python object per value. Any other block (quoted CSV fields,
escaped or nested JSON, keys in another order, a malformed line) goes through
the :mod:`csv` / :mod:`json` modules line by line, which also produces the
error message naming the line. Memory stays proportional to the wanted columns
(a few bytes per value), not to the text.

Columns come back as ``int64`` (every value an integer written canonically:
no sign other than ``-``, no leading zeros), ``float64`` or ``bool`` (JSON
numbers and literals), ``S`` (UTF-8 text; CSV fields that are not canonical
integers, JSON strings) or ``object`` (a JSON column whose values mix types,
e.g. ``1`` and ``"1"``, kept as distinct Python values).

A UTF-8 byte-order mark at the start of a file is skipped.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

__all__ = ["LogColumns", "LogFormatError", "read_columns"]

_CHUNK_BYTES = 4 << 20
_BATCH_ROWS = 200_000  # rows per typed batch on the line-by-line path
_GATHER_ELEMENTS = 4_000_000  # bytes gathered per sub-block when fields become text
_BOM = b"\xef\xbb\xbf"
_SPACE, _TAB, _CR, _LF, _QUOTE, _BACKSLASH = 32, 9, 13, 10, 34, 92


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


# ----------------------------------------------------------------------------- bytes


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


def _line_bounds(buf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive, without the newline) of every line of a block."""
    nl = np.flatnonzero(buf == _LF)
    if buf.size and (nl.size == 0 or nl[-1] != buf.size - 1):
        nl = np.r_[nl, buf.size]
    starts = np.r_[0, nl[:-1] + 1] if nl.size else np.zeros(0, np.int64)
    return starts.astype(np.int64), nl.astype(np.int64)


_WS = np.zeros(256, dtype=bool)
_WS[[_SPACE, _TAB, _CR]] = True


def _strip(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray):
    """Trim spaces, tabs and carriage returns at both ends of each field ``[s, e)``.

    ``buf`` is a padded block (:func:`_padded`): it extends past every end.
    """
    s, e = starts, ends
    while True:
        c = buf[s]
        ws = ((c == _SPACE) | (c == _TAB) | (c == _CR)) & (s < e)
        if not ws.any():
            break
        s = s + ws
    while True:
        c = buf[e - 1]  # e = 0 reads the last (padding) byte: no whitespace
        ws = ((c == _SPACE) | (c == _TAB) | (c == _CR)) & (e > s)
        if not ws.any():
            break
        e = e - ws
    return s, e


def _padded(block: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(raw [n], buf [n + 8], w8 [n])``: the block's bytes, the same with 8 zero bytes
    of padding (so gathers at any end need no clipping), and ``w8[i]`` = the 8 bytes
    from ``i`` as a little-endian ``uint64`` (a strided view)."""
    padded = block + b"\0" * 8
    buf = np.frombuffer(padded, dtype=np.uint8)
    w8 = np.ndarray((len(block),), dtype="<u8", buffer=padded, strides=(1,))
    return buf[: len(block)], buf, w8


def _csv_nonblank(buf: np.ndarray, ls: np.ndarray, le: np.ndarray, delim: int) -> np.ndarray:
    """Lines with a field that is not empty (blank lines and ``,,,`` lines are skipped)."""
    s, e = _strip(buf, ls, le)
    keep = e > s
    cand = np.flatnonzero(keep & (buf[s] == delim))
    if cand.size:  # starts with an empty field: is every field empty?
        blank = _WS.copy()
        blank[delim] = True
        for i in cand.tolist():
            if blank[buf[s[i] : e[i]]].all():
                keep[i] = False
    return keep


def _gather(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Fields ``buf[starts[i]:ends[i]]`` as a fixed-width ``S`` array."""
    n = starts.size
    lengths = ends - starts
    w = max(1, int(lengths.max(initial=0)))
    out = np.zeros((n, w), dtype=np.uint8)
    step = max(1, _GATHER_ELEMENTS // w)
    cols = np.arange(w)
    for a in range(0, n, step):
        b = min(n, a + step)
        idx = starts[a:b, None] + cols[None, :]
        inside = cols[None, :] < lengths[a:b, None]
        out[a:b] = np.where(inside, buf[np.minimum(idx, buf.size - 1)], 0)
    return out.view(f"S{w}").reshape(n)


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


_LOWMASK = np.array([(1 << (8 * n)) - 1 for n in range(8)] + [(1 << 64) - 1], dtype=np.uint64)
_TRUE_WORD = np.uint64(int.from_bytes(b"true", "little"))
_FALSE_WORD = np.uint64(int.from_bytes(b"false", "little"))


def _span_ints(w8: np.ndarray, s: np.ndarray, e: np.ndarray) -> np.ndarray | None:
    """Canonical integers of at most 8 bytes in spans ``[s, e)``, else None."""
    n = s.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    length = e - s
    if length.min() < 1 or length.max() > 8:
        return None
    word = w8[s] & _LOWMASK[length]
    neg = (word & np.uint64(0xFF)) == ord("-")
    if neg.any():
        word = np.where(neg, word >> np.uint64(8), word)
        length = length - neg
        if length.min() < 1:
            return None
    val = np.zeros(n, dtype=np.int64)
    for j in range(int(length.max())):
        d = ((word >> np.uint64(8 * j)) & np.uint64(0xFF)).astype(np.int64) - 48
        inside = j < length
        if np.any(inside & ((d < 0) | (d > 9))):
            return None
        val = np.where(inside, val * 10 + d, val)
    lead = word & np.uint64(0xFF)
    if np.any((lead == ord("0")) & (length > 1)) or np.any(neg & (lead == ord("0"))):
        return None
    return np.where(neg, -val, val)


def _fields(buf: np.ndarray, w8: np.ndarray, s: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Text fields ``[s, e)`` as ``int64`` when all are canonical integers, else ``S``."""
    ints = _span_ints(w8, s, e)
    return ints if ints is not None else _text_or_ints(_gather(buf, s, e))


def _text_or_ints(text: np.ndarray) -> np.ndarray:
    ints = _canonical_ints(text)
    return text if ints is None else ints


# ----------------------------------------------------------------------------- columns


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


def _typed_python(values: list) -> np.ndarray:
    """A batch of Python values (line-by-line path) as a typed array."""
    n = len(values)
    types = {type(v) for v in values}
    if types <= {str}:
        arr = np.array(values, dtype=str) if n else np.zeros(0, "S1")
        return np.char.encode(arr, "utf-8") if n else arr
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
    out[:] = values
    return out


# ----------------------------------------------------------------------------- CSV


def _csv_header(fh, path: str, delimiter: str) -> tuple[list[str], int]:
    raw = fh.readline()
    if raw.startswith(_BOM):
        raw = raw[len(_BOM) :]
    if not raw.strip():
        raise LogFormatError(f"{path}: the log is empty (no header, no rows)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise LogFormatError(f"{path}: line 1 (the header) is not valid UTF-8 text") from None
    header = [h.strip() for h in next(csv.reader([text], delimiter=delimiter))]
    return header, len(raw)


def _read_csv(path: str, wanted: set, delimiter: str) -> LogColumns:
    d = ord(delimiter)
    with open(path, "rb") as fh:
        header, _ = _csv_header(fh, path, delimiter)
        seen: dict = {}
        for i, h in enumerate(header):
            if h in wanted and h in seen:
                raise LogFormatError(f"{path}: column '{h}' appears twice in the header")
            seen[h] = i
        idx = {h: i for h, i in seen.items() if h in wanted}
        ncol = len(header)
        cols = {h: _Column(json_source=False) for h in idx}
        lines: list[np.ndarray] = []
        blocks = _Blocks(fh, _CHUNK_BYTES, skip_bom=False)
        for block, before in blocks:
            first_line = before + 2  # the header is line 1
            _check_utf8(block, path, first_line - 1)
            if b'"' in block:  # quoting: the csv module from here on (fields may span lines)
                head = block + blocks.pending()
                _csv_slow(path, head, fh, first_line, idx, ncol, delimiter, cols, lines)
                break
            raw, buf, w8 = _padded(block)
            ls, le = _line_bounds(raw)
            keep = _csv_nonblank(buf, ls, le, d)
            ls, le = ls[keep], le[keep]
            lineno = first_line + np.flatnonzero(keep)
            dpos = np.flatnonzero(raw == d)
            fd = np.searchsorted(dpos, ls)
            nfields = np.searchsorted(dpos, le) - fd + 1
            bad = np.flatnonzero(nfields != ncol)
            if bad.size:
                j = int(bad[0])
                raise LogFormatError(
                    f"{path}: line {int(lineno[j])} has {int(nfields[j])} fields; "
                    f"the header has {ncol}"
                )
            for h, c in idx.items():
                s = ls if c == 0 else dpos[fd + c - 1] + 1
                e = le if c == ncol - 1 else dpos[fd + c]
                s, e = _strip(buf, s, e)
                cols[h].add(_fields(buf, w8, s, e))
            lines.append(lineno)
    return LogColumns({h: c.finish() for h, c in cols.items()}, _concat_lines(lines), list(header))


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

_NUMBER_BYTES = np.zeros(256, dtype=bool)
for _c in b"0123456789+-.eE":
    _NUMBER_BYTES[_c] = True


def _words(chunks: list[bytes]):
    """Byte strings as 8-byte little-endian words (the last one overlapping the one
    before), to compare them at many positions with a few ``uint64`` gathers.

    Returns:
      ``(item [W], offset [W], mask [W], word [W])``: word ``w`` is bytes
      ``offset[w] .. offset[w] + 8`` of ``chunks[item[w]]`` (masked when shorter).
    """
    item, off, mask, words = [], [], [], []
    for j, b in enumerate(chunks):
        starts = list(range(0, max(len(b) - 8, 0) + 1, 8))
        if len(b) > 8 and starts[-1] != len(b) - 8:
            starts.append(len(b) - 8)
        for o in starts:
            chunk = b[o : o + 8]
            item.append(j)
            off.append(o)
            mask.append((1 << (8 * len(chunk))) - 1)
            words.append(int.from_bytes(chunk, "little"))
    return (
        np.array(item, dtype=np.int64),
        np.array(off, dtype=np.int64),
        np.array(mask, dtype=np.uint64),
        np.array(words, dtype=np.uint64),
    )


def _skeleton(line: bytes, nkeys: int) -> list[bytes] | None:
    """The separators of a JSON line: ``{"k1":``, ``, "k2":``, ...; None when unusual."""
    if b"\\" in line:
        return None
    pos, inside = [], False
    for i, c in enumerate(line):
        if c == _QUOTE:
            inside = not inside
        elif not inside and c in b"{}:,":
            pos.append(i)
    if len(pos) != 2 * nkeys + 1:
        return None
    return [line[pos[2 * j] : pos[2 * j + 1] + 1] for j in range(nkeys)]


class _Template:
    """Key order (and separators) of the first JSON line; blocks whose lines follow it
    are split fast."""

    def __init__(self, keys: list[str], first_line: bytes):
        self.keys = keys
        encoded = [json.dumps(k, ensure_ascii=False).encode("utf-8") for k in keys]
        self.lengths = np.array([len(b) for b in encoded], dtype=np.int64)
        self.word_key, self.word_offset, self.word_mask, self.words = _words(encoded)
        # the first line's separators ``{"k1":``, ``, "k2":`` ...: a line with exactly
        # these needs no check of its key spans one by one
        skel = _skeleton(first_line.strip(), len(keys))
        self.skeleton = skel is not None
        if skel is not None:
            self.seg_lengths = np.array([len(b) for b in skel], dtype=np.int64)
            self.seg_key, self.seg_offset, self.seg_mask, self.seg_words = _words(skel)


def _first_line(path: str) -> tuple[list[str], bytes] | None:
    """Keys and text of the first non-blank line of a JSONL file (None: not an object)."""
    with open(path, "rb") as fh:
        for lineno, raw in enumerate(fh, start=1):
            if lineno == 1 and raw.startswith(_BOM):
                raw = raw[len(_BOM) :]
            text = raw.strip()
            if not text:
                continue
            try:
                obj = json.loads(text)
            except (json.JSONDecodeError, UnicodeDecodeError):
                return None
            return (list(obj), text) if isinstance(obj, dict) else None
    return None


def _read_jsonl(path: str, wanted: set) -> LogColumns:
    first = _first_line(path)
    keys = first[0] if first else []
    plain = keys and not any(set(k) & set('{}[],:"\\') for k in keys)
    template = _Template(keys, first[1]) if plain else None
    state = {"names": list(keys), "present": None}
    cols: dict = {}
    lines: list[np.ndarray] = []
    with open(path, "rb") as fh:
        for block, before in _Blocks(fh, _CHUNK_BYTES, skip_bom=True):
            _check_utf8(block, path, before)
            done = False
            if template is not None and b"\\" not in block:
                done = _jsonl_fast(block, before + 1, template, wanted, cols, lines, state)
            if not done:
                _jsonl_slow(path, block, before + 1, wanted, cols, lines, state)
    return LogColumns(
        {h: c.finish() for h, c in cols.items()}, _concat_lines(lines), state["names"]
    )


def _per_line(pos: np.ndarray, s0: np.ndarray, e0: np.ndarray, count: int) -> np.ndarray | None:
    """Positions ``pos`` (sorted) as ``[n, count]``, row ``i`` inside line ``(s0[i], e0[i])``;
    None when some line does not hold exactly ``count`` of them."""
    n = s0.size
    if count == 0:
        if pos.size and np.any(np.searchsorted(pos, e0) - np.searchsorted(pos, s0)):
            return None
        return np.zeros((n, 0), dtype=np.int64)
    if pos.size == n * count:  # the usual case: no search needed
        m = pos.reshape(n, count)
        if np.all(m[:, 0] > s0) and np.all(m[:, -1] < e0):
            return m
        return None
    first = np.searchsorted(pos, s0)
    if np.any(np.searchsorted(pos, e0) - first != count):
        return None
    return pos[first[:, None] + np.arange(count)[None, :]]


def _blank_gap(buf: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether every byte in ``[a, b)`` (elementwise) is a space, tab or carriage return."""
    gap = b - a
    for g in range(int(gap.max(initial=0))):
        c = buf[np.minimum(a + g, b)]
        if not np.all((g >= gap) | (c == _SPACE) | (c == _TAB) | (c == _CR)):
            return False
    return True


def _jsonl_fast(block, first_line, template, wanted, cols, lines, state) -> bool:
    """Split a block whose lines all follow the template; False = use the slow path.

    A line ``{"k1": v1, "k2": v2, ...}`` of scalar values starts with ``{``, ends
    with ``}`` and has exactly ``n`` colons and ``n - 1`` commas, alternating; the
    spans between them are the keys (exactly the template's, quotes included) and
    the values (a string token with exactly its two quotes, or a token without
    quotes). A string value holding a colon or comma changes those counts, so such
    a line goes to the slow path, as do escapes and nested values (whose tokens are
    no scalars). Values of columns that are not wanted are checked for their
    bounds and quotes only.
    """
    if b"\\" in block:
        return False
    raw, buf, w8 = _padded(block)
    ls, le = _line_bounds(raw)
    s0, e0 = _strip(buf, ls, le)
    keep = e0 > s0
    s0, e0 = s0[keep], e0[keep]
    lineno = first_line + np.flatnonzero(keep)
    n = s0.size
    if n == 0:
        return True
    if np.any(buf[s0] != ord("{")) or np.any(buf[e0 - 1] != ord("}")):
        return False
    nk = len(template.keys)
    colons = _per_line(np.flatnonzero(raw == ord(":")), s0, e0, nk)
    commas = _per_line(np.flatnonzero(raw == ord(",")), s0, e0, nk - 1)
    if colons is None or commas is None:
        return False
    bounds = np.empty((n, 2 * nk + 1), dtype=np.int64)  # "{", k1 ":", v1 ",", ..., "}"
    bounds[:, 0] = s0
    bounds[:, 1:-1:2] = colons
    bounds[:, 2:-1:2] = commas
    bounds[:, -1] = e0 - 1
    if np.any(np.diff(bounds, axis=1) <= 0):
        return False
    quotes = np.flatnonzero(raw == _QUOTE)
    if template.skeleton:
        is_str = _same_skeleton(bounds, w8, quotes, template)
        if is_str is not None:
            return _jsonl_values(
                buf, w8, bounds, is_str, lineno, template, wanted, cols, lines, state
            )
    if quotes.size == 2 * nk * n:  # no string values: quotes 2j, 2j+1 delimit key j
        q = quotes.reshape(n, 2 * nk)
        ks, ke = q[:, 0::2], q[:, 1::2] + 1  # [n, nk] key spans
        if np.any(ks <= bounds[:, 0:-1:2]) or np.any(ke > bounds[:, 1::2]):
            return False
        if not (
            _blank_gap(buf, bounds[:, 0:-1:2] + 1, ks) and _blank_gap(buf, ke, bounds[:, 1::2])
        ):
            return False
        is_str = np.zeros((n, nk), dtype=bool)
    else:
        qc = np.diff(np.searchsorted(quotes, bounds), axis=1)  # quotes in each span
        if np.any(qc[:, 0::2] != 2):
            return False
        vq = qc[:, 1::2]
        is_str = vq == 2
        if np.any(~is_str & (vq != 0)):
            return False
        ks, ke = _strip(buf, bounds[:, 0:-1:2] + 1, bounds[:, 1::2])  # [n, nk] key spans
    if not np.array_equal(ke - ks, np.broadcast_to(template.lengths, ks.shape)):
        return False
    words = w8[ks[:, template.word_key] + template.word_offset] & template.word_mask
    if not np.array_equal(words, np.broadcast_to(template.words, words.shape)):
        return False
    return _jsonl_values(buf, w8, bounds, is_str, lineno, template, wanted, cols, lines, state)


def _same_skeleton(bounds, w8, quotes, template) -> np.ndarray | None:
    """When every line has the first line's separators (``{"k1":``, ``, "k2":`` ...)
    byte for byte, return which values are strings ``[n, nk]``; else None."""
    n = bounds.shape[0]
    start = bounds[:, 0:-1:2]
    if not np.array_equal(
        bounds[:, 1::2] - start + 1, np.broadcast_to(template.seg_lengths, start.shape)
    ):
        return None
    words = w8[start[:, template.seg_key] + template.seg_offset] & template.seg_mask
    if not np.array_equal(words, np.broadcast_to(template.seg_words, words.shape)):
        return None
    nk = start.shape[1]
    if quotes.size == 2 * nk * n:  # the separators hold every quote: no string values
        return np.zeros((n, nk), dtype=bool)
    vq = np.searchsorted(quotes, bounds[:, 2::2]) - np.searchsorted(quotes, bounds[:, 1::2])
    if np.any((vq != 0) & (vq != 2)):
        return None
    return vq == 2


def _jsonl_values(buf, w8, bounds, is_str, lineno, template, wanted, cols, lines, state) -> bool:
    """Parse the wanted values of a block whose structure was checked."""
    want = [j for j, key in enumerate(template.keys) if key in wanted]
    vs, ve = _strip(buf, bounds[:, 1::2][:, want] + 1, bounds[:, 2::2][:, want])
    if np.any(ve <= vs):
        return False
    is_str = is_str[:, want]
    if is_str.any() and np.any(is_str & ((buf[vs] != _QUOTE) | (buf[ve - 1] != _QUOTE))):
        return False
    parsed = {}
    for i, j in enumerate(want):
        arr = _json_values(buf, w8, vs[:, i], ve[:, i], is_str[:, i])
        if arr is None:
            return False
        parsed[template.keys[j]] = arr
    if state["present"] is None:
        state["present"] = set(parsed)
    elif set(parsed) != state["present"]:
        return False
    for key, arr in parsed.items():
        cols.setdefault(key, _Column(json_source=True)).add(arr)
    lines.append(lineno)
    return True


def _json_values(buf: np.ndarray, w8: np.ndarray, s: np.ndarray, e: np.ndarray, is_str):
    """Typed values of JSON scalar tokens ``buf[s:e]`` (``is_str``: a quoted token);
    None = let the slow path decide."""
    if is_str.all():
        return _gather(buf, s + 1, e - 1)
    if is_str.any():
        return _mixed_tokens(buf, s, e)
    head = buf[s]
    is_lit = (head == ord("t")) | (head == ord("f")) | (head == ord("n"))
    if is_lit.any():
        if not is_lit.all():
            return _mixed_tokens(buf, s, e)
        length = e - s
        word = w8[s] & _LOWMASK[np.minimum(length, 8)]
        true = (length == 4) & (word == _TRUE_WORD)
        if np.all(true | ((length == 5) & (word == _FALSE_WORD))):
            return true
        return _mixed_tokens(buf, s, e)
    ints = _span_ints(w8, s, e)
    if ints is not None:
        return ints
    tok = _gather(buf, s, e)
    mat = np.ascontiguousarray(tok).view(np.uint8).reshape(tok.size, -1)
    if not np.all(_NUMBER_BYTES[mat] | (mat == 0)):
        return None
    ints = _canonical_ints(tok)
    if ints is not None:
        return ints
    try:
        return tok.astype(np.float64)
    except ValueError:
        return None


def _mixed_tokens(buf, s, e) -> np.ndarray | None:
    """JSON tokens of mixed types (strings and numbers, say) as Python values."""
    tok = _gather(buf, s, e)
    try:
        return _typed_python([json.loads(t) for t in tok.tolist()])
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None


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
            present = {k for k in obj if k in wanted}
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
