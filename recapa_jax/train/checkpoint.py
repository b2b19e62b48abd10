"""Checkpoints with orbax ``CheckpointManager``: every N steps, keep K, the experiment
config (and a fingerprint of the saved arrays) stored as JSON beside the state.

A checkpoint is never silently loaded when it does not fit:

- a config that differs from the run's (other than logging / checkpoint cadence fields)
  raises :class:`CheckpointMismatchError` naming the fields;
- a state whose tree or shapes differ from what the run expects, unreadable files, or
  arrays whose fingerprint no longer matches the one written at save time raise
  :class:`CheckpointCorruptError`.
"""

from __future__ import annotations

import hashlib
import os

import jax
import numpy as np
import orbax.checkpoint as ocp

from recapa_jax.train.sharding import to_host
from recapa_jax.train.state import TrainState

# Train fields that may change between a run and its resumption.
RESUME_SAFE_FIELDS = ("log_every", "progress", "checkpoint_every", "keep")
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    pass


class CheckpointMismatchError(CheckpointError):
    pass


class CheckpointCorruptError(CheckpointError):
    pass


def fingerprint(tree) -> str:
    """SHA-256 over the bytes, shapes and dtypes of every leaf (in tree order)."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(to_host(tree)):
        arr = np.ascontiguousarray(np.asarray(leaf))
        h.update(jax.tree_util.keystr(path).encode())
        h.update(str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _comparable(config_dict: dict) -> dict:
    d = {k: v for k, v in config_dict.items()}
    d["train"] = {k: v for k, v in d["train"].items() if k not in RESUME_SAFE_FIELDS}
    return d


def _diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: checkpoint {a!r} != run {b!r}"]


class Checkpointer:
    """Saves and restores :class:`TrainState` under ``directory`` (created if needed)."""

    def __init__(self, directory: str, config_dict: dict, every: int = 0, keep: int = 3):
        self.directory = os.path.abspath(directory)
        self.config_dict = config_dict
        self.every = every
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "meta")
        )

    # -- saving ---------------------------------------------------------------------
    def should_save(self, step: int) -> bool:
        return self.every > 0 and step % self.every == 0

    def save(self, step: int, state: TrainState, extra: dict | None = None) -> None:
        tree = state.as_dict()
        meta = {
            "format": FORMAT_VERSION,
            "step": int(step),
            "config": self.config_dict,
            "fingerprint": fingerprint(tree),
            "extra": extra or {},
        }
        self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()

    # -- restoring ------------------------------------------------------------------
    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def read_meta(self, step: int) -> dict:
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = out["meta"]
        except Exception as err:
            raise CheckpointCorruptError(
                f"checkpoint {self.directory} step {step}: cannot read its metadata "
                f"({type(err).__name__}: {err})"
            ) from err
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
            raise CheckpointCorruptError(
                f"checkpoint {self.directory} step {step}: metadata missing or of another "
                f"format: {meta!r:.200}"
            )
        return meta

    def check_config(self, meta: dict, step: int) -> None:
        diffs = _diff(_comparable(meta["config"]), _comparable(self.config_dict))
        if diffs:
            raise CheckpointMismatchError(
                f"checkpoint {self.directory} step {step} was written by another "
                "configuration:\n  " + "\n  ".join(diffs)
            )

    def restore(self, step: int, target: TrainState) -> tuple[TrainState, dict]:
        """Restore ``step`` into the structure, shapes and shardings of ``target``."""
        meta = self.read_meta(step)
        self.check_config(meta, step)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target.as_dict())
        try:
            out = self.manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
            )
        except Exception as err:
            raise CheckpointCorruptError(
                f"checkpoint {self.directory} step {step}: the saved state does not match "
                f"the run's state or is unreadable ({type(err).__name__}: {err})"
            ) from err
        tree = out["state"]
        got = jax.tree.structure(tree)
        want = jax.tree.structure(target.as_dict())
        if got != want:
            raise CheckpointCorruptError(
                f"checkpoint {self.directory} step {step}: state tree {got} != expected {want}"
            )
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(target.as_dict()), strict=True):
            if a.shape != b.shape or a.dtype != b.dtype:
                raise CheckpointCorruptError(
                    f"checkpoint {self.directory} step {step}: array {a.shape} {a.dtype} "
                    f"where the run expects {b.shape} {b.dtype}"
                )
        if fingerprint(tree) != meta["fingerprint"]:
            raise CheckpointCorruptError(
                f"checkpoint {self.directory} step {step}: array contents do not match the "
                "fingerprint written at save time (corrupted files)"
            )
        if int(np.asarray(to_host(tree["step"]))) != int(meta["step"]):
            raise CheckpointCorruptError(
                f"checkpoint {self.directory} step {step}: stored step {tree['step']} != "
                f"{meta['step']}"
            )
        return TrainState.from_dict(tree), meta
