"""Worker processes for BabyAI (demonstrations and the vectorised environment).

Workers are started with multiprocessing's ``spawn`` context (a fresh interpreter:
the parent may have JAX loaded, which is not fork-safe) and talk to the parent over
one duplex pipe each: the parent sends ``(command, payload)``, the worker answers
``("ok", result)`` or ``("error", traceback)``, which the parent raises as
:class:`WorkerError`. Workers are daemonic, die with their parent
(``_bootstrap.py``) and are joined, then terminated, then killed on :meth:`close`.

A plain ``spawn`` start makes each child re-import the parent's ``__main__`` module
(``python -m experiments.x`` re-runs ``experiments/x.py``'s top level, typically JAX,
MuJoCo and the whole project: seconds and hundreds of MB per worker). These workers
need nothing from it (their code is ``_bootstrap.py`` and this package), so while a
worker starts, ``sys.modules["__main__"]`` is swapped for an empty module (under a
lock, restored at once): the child is prepared without a main module. Entry points
therefore need no ``if __name__ == "__main__"`` guard on this package's account.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import runpy
import sys
import threading
import types
from multiprocessing.connection import wait

START_METHOD = "spawn"
_BOOTSTRAP = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_bootstrap.py")


_START_LOCK = threading.Lock()


@contextlib.contextmanager
def _without_main():
    """Hide the parent's ``__main__`` from ``multiprocessing.spawn``'s preparation data
    (see the module docstring)."""
    with _START_LOCK:
        main = sys.modules.get("__main__")
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            yield
        finally:
            if main is None:
                del sys.modules["__main__"]
            else:
                sys.modules["__main__"] = main


class WorkerError(RuntimeError):
    """A worker failed; the message holds its traceback."""


class Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self, name: str = "babyai-worker"):
        ctx = mp.get_context(START_METHOD)
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(
            target=runpy.run_path,
            args=(_BOOTSTRAP,),
            kwargs={
                "init_globals": {"CONN": child, "PARENT_PID": os.getpid()},
                "run_name": "__recapa_babyai_worker__",
            },
            name=name,
            daemon=True,
        )
        with _without_main():
            self.proc.start()
        child.close()
        self.pid, self.name, self.closed = self.proc.pid, name, False

    def send(self, command: str, payload=None) -> None:
        self.conn.send((command, payload))

    def recv(self):
        try:
            status, result = self.conn.recv()
        except (EOFError, OSError) as e:
            self.proc.join(1.0)
            code = self.proc.exitcode
            raise WorkerError(
                f"BabyAI worker {self.name} (pid {self.pid}) died (exit code {code})"
            ) from e
        if status == "error":
            raise WorkerError(f"BabyAI worker {self.name} (pid {self.pid}) failed:\n{result}")
        return result

    def call(self, command: str, payload=None):
        self.send(command, payload)
        return self.recv()

    def close(self, timeout: float = 5.0) -> None:
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(OSError, ValueError):  # a worker already gone
            self.conn.send(("close", None))
        self.proc.join(timeout)
        for stop in (self.proc.terminate, self.proc.kill):  # still running: SIGTERM, SIGKILL
            if self.proc.is_alive():
                stop()
                self.proc.join(timeout)
        self.conn.close()
        self.proc.close()


def start_workers(n: int, name: str = "babyai-worker") -> list[Worker]:
    """Start ``n`` workers (closing the started ones if one fails to start)."""
    workers: list[Worker] = []
    try:
        for i in range(n):
            workers.append(Worker(f"{name}-{i}"))
    except BaseException:
        for w in workers:
            w.close()
        raise
    return workers


def run_pool(command: str, payloads: list, num_workers: int, done=None, sizes=None) -> list:
    """Each payload sent as ``(command, payload)`` to a free worker (at most
    ``num_workers``, started here and closed after), handed out as workers free up.
    -> the results in payload order. ``done(sizes[i])`` is called as payload i returns
    (a progress bar's ``update``; ``sizes`` default 1 each)."""
    results: list = [None] * len(payloads)
    if not payloads:
        return results
    workers = start_workers(min(num_workers, len(payloads)), name=f"babyai-{command}")
    todo, busy = list(range(len(payloads))), {}  # busy: a worker's pipe -> (worker, item)

    def give(w):
        i = todo.pop(0)
        w.send(command, payloads[i])
        busy[w.conn] = (w, i)

    try:
        for w in workers:  # one item each: there are no more workers than items
            give(w)
        while busy:
            for conn in wait(list(busy)):
                w, i = busy.pop(conn)
                results[i] = w.recv()
                if done is not None:
                    done(1 if sizes is None else sizes[i])
                if todo:
                    give(w)
    finally:
        for w in workers:
            w.close()
    return results
