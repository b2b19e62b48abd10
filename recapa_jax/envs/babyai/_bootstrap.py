"""Entry point of a BabyAI worker process (run by ``runpy.run_path`` in a process the
``spawn`` context started; see ``_procs.py``). Globals set by the parent: ``CONN``
(this worker's end of the pipe) and ``PARENT_PID``.

Two things happen before the worker loop is imported:

1. the worker asks the kernel for SIGTERM when its parent dies
   (``prctl(PR_SET_PDEATHSIG)``, Linux), and exits at once if the parent is already
   gone; a broken pipe ends the loop too, so no worker outlives the parent;
2. ``recapa_jax.envs`` is registered as a bare namespace (its ``__path__`` only)
   unless the parent's ``__main__`` already imported it: its ``__init__`` builds the
   MJX suite (JAX, MuJoCo: ~5 s and ~300 MB per process), none of which a BabyAI
   worker needs.
"""

import contextlib
import ctypes
import os
import signal
import sys
import types

import recapa_jax


def _die_with_parent(parent_pid: int) -> None:
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the broken pipe ends it
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:
        os._exit(1)


def _light_envs_package() -> None:
    if "recapa_jax.envs" in sys.modules:
        return
    stub = types.ModuleType("recapa_jax.envs")
    stub.__path__ = [os.path.join(os.path.dirname(recapa_jax.__file__), "envs")]
    stub.__package__ = "recapa_jax.envs"
    sys.modules["recapa_jax.envs"] = stub
    recapa_jax.envs = stub


_die_with_parent(PARENT_PID)  # noqa: F821 - set by the parent through init_globals
_light_envs_package()

from recapa_jax.envs.babyai import _worker  # noqa: E402

_worker.serve(CONN)  # noqa: F821
