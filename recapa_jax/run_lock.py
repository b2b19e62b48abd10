"""One writer per results folder: an advisory lock (``fcntl.flock``) on
``<out>/.writer.lock.tmp`` (a name the manifest check ignores), held for a run's lifetime
by every entry point that writes a results folder (process 0 of a multi-process run),
taken before the folder's manifest is checked. The file names the holder's process id and
host; the kernel releases the lock however the holder ends, and a clean exit empties the
file, so a named holder of a free lock has died (taken over, said in one line).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
from collections.abc import Callable, Iterator

from recapa_jax.errors import RunFolderError
from recapa_jax.manifest import validate_out

LOCK_NAME = ".writer.lock.tmp"


def _holder(fd: int) -> str:
    """``process <pid> on <host>`` as written in the lock file, '' when it is empty."""
    words = os.pread(fd, 512, 0).decode(errors="replace").split()
    return f"process {words[0]} on {words[1]}" if len(words) >= 2 else ""


@contextlib.contextmanager
def hold(out: str, echo: Callable[[str], None] = print, primary: bool = True) -> Iterator[None]:
    """Hold ``out``'s writer lock while the block runs (``primary=False``: another
    process of this run holds it; nothing is done). Creates ``out`` if needed.

    Raises RunFolderError (one line naming the holder's process id and host) when a live
    process holds the lock."""
    if not primary:
        yield
        return
    validate_out(out)
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, LOCK_NAME)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderError(
                f"{out} is in use by {_holder(fd) or 'another process'} (lock {path}): "
                "wait for that run to end, or use --out <another folder>"
            ) from None
        if left := _holder(fd):
            echo(f"taking over the lock of {out} left by {left}, which has ended")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the lock
