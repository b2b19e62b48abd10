"""recapa-jax: ReCAPA (hierarchical predictive correction against cascading
failures in long-horizon embodied agents) in JAX/Flax.

Sub-packages: ``envs`` (the MJX household suite and BabyAI), ``data`` (demonstrations,
windows, hard negatives), ``models`` (Flax modules), ``losses``, ``ot`` (Sinkhorn),
``train`` (the data-parallel train step, checkpoints), ``inference`` (the three-tier
correction), ``metrics`` (EPR / PAC, standalone NumPy), ``suites`` (one adapter per
benchmark), ``reporting``; the run itself: :mod:`.config`, :mod:`.pipeline`, :mod:`.sweep`."""

import contextlib
import importlib.abc
import importlib.machinery
import io
import sys

_WARP_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")


class _QuietWarp(importlib.abc.MetaPathFinder):
    """Why: mujoco-mjx ``print``s ``Failed to import warp`` / ``mujoco_warp`` (stdout) when
    the optional warp-lang is absent, and we never use MJX's Warp backend: drop those two
    lines when ``mujoco.mjx.warp`` loads (first imported, lazily, with ``mujoco.mjx``)."""

    def find_spec(self, name, path, target=None):
        if name != "mujoco.mjx.warp":
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            run = spec.loader.exec_module

            def exec_module(module):
                with contextlib.redirect_stdout(io.StringIO()) as out:
                    run(module)
                lines = out.getvalue().splitlines(keepends=True)
                sys.stdout.write("".join(x for x in lines if not x.startswith(_WARP_NOISE)))

            spec.loader.exec_module = exec_module
        return spec


sys.meta_path.insert(0, _QuietWarp())

__version__ = "0.1.0"
