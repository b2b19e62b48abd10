"""The project's one atomic writer of results files: a temp file in the same folder,
then ``os.replace``, so a killed or failed run never leaves a half-written file behind.
matplotlib, an optional dependency, loads only when a figure is saved."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import tempfile

import numpy as np

from recapa_jax.errors import with_path


def json_default(o):
    """``json.dump`` hook for NumPy scalars and arrays."""
    if isinstance(o, np.generic | np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@functools.cache
def _file_mode() -> int:
    """The mode a new file gets under the process umask (``mkstemp`` creates 0600)."""
    mask = os.umask(0o022)  # the only way to read the umask is to set it
    os.umask(mask)
    return 0o666 & ~mask


def _names_temp(filename, folder: str, path: str) -> bool:
    """Whether an OSError's ``filename`` is None or one of ``path``'s temp files."""
    if filename is None:
        return True
    name = os.fsdecode(filename) if isinstance(filename, bytes) else str(filename)
    return os.path.dirname(os.path.abspath(name)) == folder and os.path.basename(name).startswith(
        f".{os.path.basename(path)}."
    )


@contextlib.contextmanager
def atomic_path(path: str):
    """Yield a temp path beside ``path`` (its folder created if missing); on success it
    replaces ``path``. On any failure the temp file is removed, ``path`` keeps its old
    content and an ``OSError`` names ``path``, not the temp file."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    tmp = None
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
        os.close(fd)
        os.chmod(tmp, _file_mode())
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)  # flush to disk before the rename: a full disk
        try:  # or a lost write shows here, not as an empty file after a crash
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as err:
        if err.errno is None or not _names_temp(err.filename, folder, path):
            raise
        raise with_path(OSError(err.errno, err.strerror), path, "writing") from err
    finally:
        if tmp is not None and os.path.exists(tmp):
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def check_writable(path) -> None:
    """Fail early (IsADirectoryError, PermissionError, OSError) when ``path`` cannot be
    written, before any long computation."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise IsADirectoryError(21, "Is a directory", path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(13, "Permission denied", folder)


def write_text(path: str, text: str) -> str:
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(text)
    return path


def write_json(path: str, obj, indent: int = 2) -> str:
    return write_text(path, json.dumps(obj, indent=indent, default=json_default) + "\n")


def write_jsonl(path: str, columns: dict) -> str:
    """Columns {name: [M]} -> one JSON object per row."""
    keys = list(columns)
    cols = [np.asarray(columns[k]).tolist() for k in keys]
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        for row in zip(*cols, strict=True):
            f.write(json.dumps(dict(zip(keys, row, strict=True))) + "\n")
    return path


def flatten_logs(logs) -> dict:
    """StepLogs -> {field: array} (``extras`` entries as ``extras.<name>``) for an .npz."""
    d = {}
    for f in dataclasses.fields(logs):
        v = getattr(logs, f.name)
        if isinstance(v, dict):
            d.update({f"extras.{k}": np.asarray(x) for k, x in v.items()})
        else:
            d[f.name] = np.asarray(v)
    return d


def write_npz(path: str, arrays: dict) -> str:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def save_figure(fig, path: str, dpi: int = 120) -> str:
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt

    ext = os.path.splitext(path)[1].lstrip(".") or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=ext)
    plt.close(fig)
    return path
