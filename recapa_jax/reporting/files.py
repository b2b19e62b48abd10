"""Writing results files atomically: a temp file in the same folder, then ``os.replace``,
so a killed or failed run never leaves a half-written ``config.json``, ``metrics.json``,
``results.md`` or log file behind (readers see the old file or the new one)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import tempfile

import numpy as np


def json_default(o):
    """``json.dump`` hook for NumPy scalars and arrays."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@contextlib.contextmanager
def atomic_path(path: str):
    """Yield a temp path beside ``path``; on success it replaces ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
            for k, x in v.items():
                d[f"extras.{k}"] = np.asarray(x)
        else:
            d[f.name] = np.asarray(v)
    return d


def write_npz(path: str, arrays: dict) -> str:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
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
