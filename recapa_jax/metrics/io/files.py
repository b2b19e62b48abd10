"""Output files written atomically: a temporary file in the target's folder, then
``os.replace``, so a reader never sees a half-written result and an interrupted
run leaves the previous file (or none) in place."""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator

__all__ = ["atomic_target", "atomic_write_text", "check_writable"]


@contextlib.contextmanager
def atomic_target(path) -> Iterator[str]:
    """Yield a temporary path next to ``path`` (same extension); on success it
    replaces ``path``, on an exception it is removed.

    The folder of ``path`` is created if missing.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    base = os.path.basename(path)
    ext = os.path.splitext(base)[1]
    tmp = os.path.join(folder, f".{base}.{secrets.token_hex(4)}.tmp{ext}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_target`)."""
    with atomic_target(path) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)


def check_writable(path) -> None:
    """Fail early when ``path`` cannot be written (before any long computation).

    Raises:
      IsADirectoryError: ``path`` is a folder.
      PermissionError / OSError: its folder cannot be created or written.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise IsADirectoryError(21, "Is a directory", path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(13, "Permission denied", folder)
