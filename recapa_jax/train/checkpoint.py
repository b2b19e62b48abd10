"""Checkpoints with orbax ``CheckpointManager``: every N steps, keep K, the experiment
config (and a fingerprint of the saved arrays) stored as JSON beside the state.

A checkpoint is never silently loaded when it does not fit, and every fault is one line
(:mod:`recapa_jax.errors` prints it without a traceback):

- a config that differs from the run's (other than logging / checkpoint cadence fields)
  raises :class:`CheckpointMismatchError` naming the fields (checkpoint -> run values)
  and the two ways on (``--out`` elsewhere, ``--overwrite``);
- a state whose tree or shapes differ from what the run expects, unreadable files, or
  arrays whose fingerprint no longer matches the one written at save time make that
  step *corrupt* (:class:`CheckpointCorruptError`, naming the step and what failed).

**Resuming takes the newest intact checkpoint** (:meth:`Checkpointer.restore_latest`,
used by ``train`` and by ``load_checkpoint`` without a step): a corrupt newest step is
reported in one warning line (which step, what failed, which step is used instead) and
the next older one is tried; the older ones exist because ``keep`` > 1, and training
from an older step repeats the same losses (per-step keys are ``fold_in(key, step)``),
so falling back loses time, never correctness. Before training on, ``train`` moves the
corrupt steps aside to ``<checkpoints>/.corrupt-<step>-<time>/`` (kept for inspection;
orbax could not save that step again while its folder exists). Only when no step is
intact is it an error: one-line :class:`CheckpointCorruptError` listing each step's
fault. An explicit ``load_checkpoint(step=N)`` never falls back.

**Stray entries under the checkpoints folder are ignored with a warning**: orbax takes
every folder with a numeric name as a step (``_StandardNameFormat._build_metadata``
only matches the name and checks it is not an ``.orbax-checkpoint-tmp`` folder), so a
stray ``checkpoints/9999/`` would be the "latest step". Here a step is a numeric folder
holding orbax's ``_CHECKPOINT_METADATA`` (written when a save is finalised); the
manager lists steps through :class:`_CheckpointsOnly`, which drops the others before
orbax sees them (so they are also never deleted by ``max_to_keep``). Unfinished saves
(``*.orbax-checkpoint-tmp*``) and hidden names are skipped silently.

Disk faults while saving (orbax / TensorStore wrap them) are re-raised as the
``OSError`` they are, naming the step folder: ``error: no space left on device while
saving a checkpoint to out/checkpoints/500``.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import re
import sys
from collections.abc import Callable

import jax
import numpy as np
import orbax.checkpoint as ocp

from recapa_jax.errors import (
    WAYS_ON,
    RunError,
    diff_fields,
    exception_chain,
    find_os_error,
    format_diffs,
    one_line,
    warn,
)
from recapa_jax.train.config import RESUME_SAFE_FIELDS
from recapa_jax.train.sharding import to_host
from recapa_jax.train.state import TrainState

FORMAT_VERSION = 1
ITEMS = ("state", "meta")
FINALIZED_MARKER = "_CHECKPOINT_METADATA"  # orbax writes it into a finished step folder
META_FILE = "metadata"  # JsonSave's file inside the ``meta`` item folder
ORBAX_TMP = ".orbax-checkpoint-tmp"
CORRUPT_PREFIX = ".corrupt-"
STRAY_PREFIX = ".stray-"
_STEP_NAME = re.compile(r"^(0|[1-9]\d*)$")


class CheckpointError(RunError):
    pass


class CheckpointMismatchError(CheckpointError):
    pass


class CheckpointCorruptError(CheckpointError):
    """A checkpoint step that cannot be used; ``step`` and ``reason`` say which and why."""

    def __init__(self, message: str, step: int | None = None, reason: str = ""):
        super().__init__(message)
        self.step = step
        self.reason = reason or message


# ---- fingerprints -----------------------------------------------------------------------
def fingerprint(tree) -> str:
    """SHA-256 over the bytes, shapes and dtypes of every leaf (in tree order). The
    fingerprint of format-1 checkpoints written before ``content_fingerprint``."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(to_host(tree)):
        arr = np.ascontiguousarray(np.asarray(leaf))
        h.update(jax.tree_util.keystr(path).encode())
        h.update(str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _key_name(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def leaf_digests(tree) -> tuple[str, dict]:
    """(content fingerprint, {leaf name: short digest}) of ``tree``.

    The fingerprint is a SHA-256 over (name, dtype, shape, bytes) of every leaf, leaves
    named by their key names joined by ``/`` and taken in sorted name order: the same for
    the saved tree and for the tree orbax restores without a target (where named tuples
    come back as dicts and tuples as lists), so a checkpoint can be verified without
    building the run's state. The per-leaf digests name the damaged arrays.
    """
    leaves = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(to_host(tree)):
        leaves.append(("/".join(_key_name(k) for k in path), leaf))
    h, per_leaf = hashlib.sha256(), {}
    for name, leaf in sorted(leaves, key=lambda x: x[0]):
        arr = np.ascontiguousarray(np.asarray(leaf))
        head = name.encode() + b"\0" + str(arr.dtype).encode() + str(arr.shape).encode()
        h.update(head)
        h.update(arr.tobytes())
        per_leaf[name] = hashlib.sha256(head + arr.tobytes()).hexdigest()[:16]
    return h.hexdigest(), per_leaf


def content_fingerprint(tree) -> str:
    """The fingerprint of :func:`leaf_digests`."""
    return leaf_digests(tree)[0]


# ---- what is in a checkpoints folder (no orbax, no JAX backend) -------------------------
def entry_kind(directory: str, name: str) -> str:
    """``"step"`` (a finalised orbax step folder), ``"skip"`` (unfinished save, hidden
    name) or ``"stray"`` (anything else: ignored with a warning)."""
    if name.startswith(".") or ORBAX_TMP in name:
        return "skip"
    path = os.path.join(directory, name)
    if _STEP_NAME.match(name) and os.path.isdir(path):
        if os.path.isfile(os.path.join(path, FINALIZED_MARKER)):
            return "step"
    return "stray"


def _stray_reason(directory: str, name: str) -> str:
    path = os.path.join(directory, name)
    if not os.path.isdir(path):
        return "not a folder"
    if _STEP_NAME.match(name):
        return f"a numeric folder without orbax's {FINALIZED_MARKER}"
    return "not a step number"


def read_meta_file(step_dir: str) -> dict:
    """The ``meta`` item of a step folder, read as JSON (no orbax). Raises OSError or
    ValueError."""
    with open(os.path.join(step_dir, "meta", META_FILE)) as f:
        meta = json.load(f)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
        raise ValueError(f"metadata missing or of another format: {meta!r:.120}")
    return meta


@dataclasses.dataclass(frozen=True)
class CheckpointScan:
    """What :func:`inspect_checkpoints` found. ``steps``: finalised step folders
    (ascending); ``corrupt``: {step: what failed}; ``latest_step``: the newest step that
    passed the checks made (None: none); ``stray``: ignored entries."""

    directory: str
    steps: tuple[int, ...]
    corrupt: dict
    latest_step: int | None
    stray: tuple[str, ...]


def inspect_checkpoints(directory: str, verify: bool = False) -> CheckpointScan:
    """Look at a checkpoints folder without writing anything.

    A step passes when its folder is finalised, holds the ``state`` and ``meta`` items
    and its metadata parses; with ``verify=True`` also when its arrays restore and match
    their fingerprint (a full read of the step, through orbax: call it after
    ``jax.distributed.initialize`` in multi-process runs). Newest first, it stops at the
    first step that passes.
    """
    if not os.path.isdir(directory):
        return CheckpointScan(directory, (), {}, None, ())
    steps, stray = [], []
    for name in sorted(os.listdir(directory)):
        kind = entry_kind(directory, name)
        if kind == "step":
            steps.append(int(name))
        elif kind == "stray":
            stray.append(name)
    steps.sort()
    corrupt, latest, reader = {}, None, None
    try:
        for step in reversed(steps):
            step_dir = os.path.join(directory, str(step))
            try:
                missing = [i for i in ITEMS if not os.path.isdir(os.path.join(step_dir, i))]
                if missing:
                    raise ValueError(f"its {' and '.join(missing)} item is missing")
                read_meta_file(step_dir)
                if verify:
                    if reader is None:
                        reader = Checkpointer(directory, None, create=False, warn_stray=False)
                    reader.verify(step)
            except CheckpointCorruptError as err:
                corrupt[step] = err.reason
                continue
            except (OSError, ValueError) as err:
                corrupt[step] = _reason(err)
                continue
            latest = step
            break
    finally:
        if reader is not None:
            reader.close()
    return CheckpointScan(directory, tuple(steps), corrupt, latest, tuple(stray))


@dataclasses.dataclass(frozen=True)
class _CheckpointsOnly:
    """An orbax ``NameFormat``: the standard step names (``<step>``), minus folders that
    are not finalised orbax checkpoints (see the module docstring)."""

    base: object = dataclasses.field(default_factory=ocp.step.standard_name_format)

    def build_name(self, step: int) -> str:
        return self.base.build_name(step)

    def find_all(self, base_path):
        for m in self.base.find_all(base_path):
            if entry_kind(os.fspath(base_path), m.path.name) == "step":
                yield m

    def find_step(self, base_path, step: int):
        m = self.base.find_step(base_path, step)
        if entry_kind(os.fspath(base_path), m.path.name) != "step":
            raise ValueError(f"no finalised checkpoint for step {step} under {base_path}")
        return m


# ---- config checks ----------------------------------------------------------------------
def _comparable(config_dict: dict) -> dict:
    d = {k: v for k, v in config_dict.items()}
    if isinstance(d.get("train"), dict):
        d["train"] = {k: v for k, v in d["train"].items() if k not in RESUME_SAFE_FIELDS}
    return d


def _reason(err: BaseException, limit: int = 200) -> str:
    """One short clause for what failed (TensorStore messages carry a spec dump: cut)."""
    text = str(err).split(" See full TensorStore details")[0]
    text = one_line(text, limit) if text else ""
    name = type(err).__name__
    return f"{name}: {text}" if text else name


_DAMAGED = (
    "array contents do not match the fingerprint written at save time (damaged data files "
    "under state/)"
)
_TS_READ = re.compile(r'(?:^|\s)([A-Z_]+): Error reading "([^"/]+)[^"]*"')


def _state_read_reason(err: BaseException, state_dir: str) -> str | None:
    """What failed when orbax could not read a step's ``state`` item, in a few words
    (None: not recognised)."""
    m = next((m for e in exception_chain(err) if (m := _TS_READ.search(str(e)))), None)
    if m:  # TensorStore: OUT_OF_RANGE / DATA_LOSS ... Error reading "<array>/<chunk>"
        return (
            f"array {m.group(2).replace('.', '/')} cannot be read ({m.group(1)}: a data file "
            "under state/ is truncated or damaged)"
        )
    try:
        with open(os.path.join(state_dir, "_METADATA")) as f:
            json.load(f)
    except (OSError, ValueError) as e:
        return f"state/_METADATA cannot be read ({_reason(e, 80)})"
    if isinstance(err, _NoStateMetadata):
        return "orbax cannot read the state's tree metadata (state/manifest.ocdbt or state/d/)"
    return None


class _NoStateMetadata(Exception):
    pass


def _quiet_closed_loop_callbacks() -> None:
    """After a failed TensorStore read, the reads still in flight complete on orbax's
    already closed asyncio loop, and each prints ``RuntimeError: Event loop is closed``
    through ``sys.unraisablehook`` (tens to hundreds of traceback lines after the one-line
    error, some at interpreter exit). Drop exactly those; everything else goes on to the
    previous hook. Installed on the first failed read only."""
    prev = sys.unraisablehook
    if getattr(prev, "_recapa_quiet", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        prev(unraisable)

    hook._recapa_quiet = True
    sys.unraisablehook = hook


def _stamp() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")


class Checkpointer:
    """Saves and restores :class:`TrainState` under ``directory`` (created if needed).

    ``config_dict``: the run's ``TrainingConfig.to_dict()`` (None: read-only inspection,
    no config check). Stray entries of ``directory`` are ignored with one warning line.
    """

    def __init__(
        self,
        directory: str,
        config_dict: dict | None,
        every: int = 0,
        keep: int = 3,
        *,
        create: bool = True,
        warn_stray: bool = True,
    ):
        self.directory = os.path.abspath(directory)
        self.config_dict = config_dict
        self.every = every
        if warn_stray and os.path.isdir(self.directory):
            stray = [
                n
                for n in sorted(os.listdir(self.directory))
                if entry_kind(self.directory, n) == "stray"
            ]
            if stray:
                listed = ", ".join(f"{n} ({_stray_reason(self.directory, n)})" for n in stray[:5])
                more = f" and {len(stray) - 5} more" if len(stray) > 5 else ""
                warn(
                    f"ignoring entries of {self.directory} that are not checkpoints: {listed}{more}"
                )
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=create, step_name_format=_CheckpointsOnly()
        )
        try:
            self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=ITEMS)
        except Exception as err:
            fault = self._os_fault(err, self.directory, "creating the checkpoints folder")
            if fault is err:
                raise
            raise fault from err

    # -- faults ---------------------------------------------------------------------
    def _os_fault(self, err: BaseException, path: str, operation: str) -> BaseException:
        """The OSError behind ``err`` (a full disk inside a TensorStore error, say) naming
        ``path`` and ``operation``; ``err`` itself when there is none (a bug keeps its
        traceback)."""
        os_err = find_os_error(err)
        if os_err is None or not os_err.errno:
            return err
        new = OSError(os_err.errno, os_err.strerror or os.strerror(os_err.errno), path)
        new.operation = operation
        return new

    # -- saving ---------------------------------------------------------------------
    def should_save(self, step: int) -> bool:
        return self.every > 0 and step % self.every == 0

    def save(self, step: int, state: TrainState, extra: dict | None = None) -> None:
        tree = state.as_dict()
        overall, per_leaf = leaf_digests(tree)
        meta = {
            "format": FORMAT_VERSION,
            "step": int(step),
            "config": self.config_dict,
            "content_fingerprint": overall,
            "leaf_digests": per_leaf,
            "extra": extra or {},
        }
        step_dir = os.path.join(self.directory, str(step))
        if os.path.lexists(step_dir) and entry_kind(self.directory, str(step)) == "stray":
            aside = os.path.join(self.directory, f"{STRAY_PREFIX}{step}-{_stamp()}")
            os.rename(step_dir, aside)
            warn(f"moved {step_dir} (not a checkpoint) to {aside} to save step {step}")
            self.manager.reload()
        try:
            self.manager.save(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)
                ),
                force=True,
            )
        except Exception as err:
            fault = self._os_fault(err, step_dir, "saving a checkpoint to")
            if fault is err:
                raise
            raise fault from err

    def wait(self) -> None:
        try:
            self.manager.wait_until_finished()
        except Exception as err:
            fault = self._os_fault(err, self.directory, "saving a checkpoint to")
            if fault is err:
                raise
            raise fault from err

    def close(self) -> None:
        self.wait()
        self.manager.close()

    # -- listing --------------------------------------------------------------------
    def latest_step(self) -> int | None:
        """The newest finalised step (not checked for corruption; None: none)."""
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def latest_intact_step(self) -> int | None:
        """The newest step whose arrays restore and match their fingerprint (reads each
        step tried in full; no run state needed), None when none is."""
        for step in reversed(self.all_steps()):
            try:
                self.verify(step)
            except CheckpointCorruptError:
                continue
            return step
        return None

    # -- restoring ------------------------------------------------------------------
    def _corrupt(self, step: int, reason: str) -> CheckpointCorruptError:
        return CheckpointCorruptError(
            f"checkpoint {self.directory} step {step} is corrupt: {reason}", step, reason
        )

    def read_meta(self, step: int) -> dict:
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = out["meta"]
        except Exception as err:
            raise self._corrupt(step, f"cannot read its metadata ({_reason(err)})") from err
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
            raise self._corrupt(step, f"metadata missing or of another format: {meta!r:.120}")
        return meta

    def check_config(self, meta: dict, step: int) -> None:
        if self.config_dict is None:
            return
        diffs = diff_fields(_comparable(meta["config"]), _comparable(self.config_dict))
        if diffs:
            raise CheckpointMismatchError(
                f"checkpoint {self.directory} step {step} was written by another "
                f"configuration (checkpoint -> this run: {format_diffs(diffs)}): {WAYS_ON}"
            )

    def _check_fingerprint(self, step: int, tree, meta: dict) -> None:
        if "content_fingerprint" not in meta:  # format-1 checkpoints written before it
            if fingerprint(tree) != meta.get("fingerprint"):
                raise self._corrupt(step, _DAMAGED)
            return
        overall, per_leaf = leaf_digests(tree)
        if overall == meta["content_fingerprint"]:
            return
        saved = meta.get("leaf_digests") or {}
        bad = sorted(k for k in set(saved) | set(per_leaf) if saved.get(k) != per_leaf.get(k))
        if not saved or not bad:
            raise self._corrupt(step, _DAMAGED)
        more = f" and {len(bad) - 2} more" if len(bad) > 2 else ""
        raise self._corrupt(
            step,
            f"array{'s' if len(bad) > 1 else ''} {', '.join(bad[:2])}{more} differ from what "
            "was saved (damaged data files under state/)",
        )

    def verify(self, step: int) -> dict:
        """Read step ``step`` in full without a target (arrays as NumPy) and check its
        fingerprint -> its metadata. Raises CheckpointCorruptError."""
        meta = self.read_meta(step)
        if "content_fingerprint" not in meta:
            return meta  # format-1: only restore() against the run's state can check it
        path = os.path.join(self.directory, str(step), "state")
        ckptr = ocp.PyTreeCheckpointer()
        try:
            step_meta = ckptr.metadata(path)
            item = getattr(step_meta, "item_metadata", None)
            if item is None or getattr(item, "tree", None) is None:
                raise _NoStateMetadata()
            restore_args = jax.tree.map(
                lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item.tree
            )
            tree = ckptr.restore(path, args=ocp.args.PyTreeRestore(restore_args=restore_args))
        except Exception as err:
            _quiet_closed_loop_callbacks()
            reason = _state_read_reason(err, path) or f"its state cannot be read ({_reason(err)})"
            raise self._corrupt(step, reason) from err
        finally:
            ckptr.close()
        self._check_fingerprint(step, tree, meta)
        return meta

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
            _quiet_closed_loop_callbacks()
            reason = _state_read_reason(err, os.path.join(self.directory, str(step), "state"))
            raise self._corrupt(
                step,
                reason
                or "the saved state does not match the run's state or is unreadable "
                f"({_reason(err)})",
            ) from err
        tree = out["state"]
        got = jax.tree.structure(tree)
        want = jax.tree.structure(target.as_dict())
        if got != want:
            raise self._corrupt(
                step,
                f"its state tree ({got.num_leaves} arrays) is not the run's "
                f"({want.num_leaves} arrays): written by another version of the model code?",
            )
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(target.as_dict()), strict=True):
            if a.shape != b.shape or a.dtype != b.dtype:
                raise self._corrupt(
                    step, f"array {a.shape} {a.dtype} where the run expects {b.shape} {b.dtype}"
                )
        self._check_fingerprint(step, tree, meta)
        if int(np.asarray(to_host(tree["step"]))) != int(meta["step"]):
            raise self._corrupt(step, f"stored step {tree['step']} != {meta['step']}")
        return TrainState.from_dict(tree), meta

    def restore_latest(
        self,
        make_target: Callable[[int], TrainState],
        *,
        move_aside_corrupt: bool = False,
        min_step: int = 1,
    ) -> Restored | None:
        """Restore the newest intact step >= ``min_step``; None when there is no step.
        ``make_target(step)`` builds the state to restore into (called only for a step
        whose config matches).

        Corrupt steps are skipped with ONE warning line (which steps, what failed, which
        step is used); with ``move_aside_corrupt`` they also move to
        ``.corrupt-<step>-<time>/`` (for a run that will save those steps again; with
        several processes let one call :meth:`move_aside` instead). A config mismatch
        raises at once (CheckpointMismatchError); no intact step raises
        CheckpointCorruptError (one line, every step's fault).
        """
        steps = [s for s in self.all_steps() if s >= min_step]
        corrupt: list[CheckpointCorruptError] = []
        for step in reversed(steps):
            try:
                meta = self.read_meta(step)
                self.check_config(meta, step)  # before building anything
                state, meta = self.restore(step, make_target(step))
            except CheckpointCorruptError as err:
                corrupt.append(err)
                continue
            skipped = tuple(e.step for e in corrupt)
            if corrupt:
                moved = self.move_aside(skipped) if move_aside_corrupt else []
                faults = "; ".join(f"step {e.step}: {e.reason}" for e in corrupt)
                kept = f"; moved to {', '.join(moved)}" if moved else ""
                which = ", ".join(map(str, skipped))
                warn(
                    f"checkpoint step{'s' if len(skipped) > 1 else ''} {which} in "
                    f"{self.directory} corrupt ({faults}{kept}); resuming from step {step}, "
                    "the newest intact checkpoint"
                )
            return Restored(step, state, meta, skipped)
        if corrupt:
            faults = "; ".join(f"step {e.step}: {one_line(e.reason, 160)}" for e in corrupt[:3])
            if len(corrupt) > 3:
                faults += f"; and {len(corrupt) - 3} more"
            raise CheckpointCorruptError(
                f"no intact checkpoint in {self.directory} ({faults}): {WAYS_ON}",
                corrupt[0].step,
                faults,
            )
        return None

    def move_aside(self, steps) -> list[str]:
        """Rename step folders to ``.corrupt-<step>-<time>`` (hidden from orbax, kept for
        inspection) and reload the manager's step list -> the new names."""
        moved = []
        for step in steps:
            src = os.path.join(self.directory, str(step))
            if not os.path.isdir(src):
                continue
            dst = os.path.join(self.directory, f"{CORRUPT_PREFIX}{step}-{_stamp()}")
            os.rename(src, dst)
            moved.append(os.path.basename(dst))
        self.manager.reload()
        return moved


@dataclasses.dataclass(frozen=True)
class Restored:
    """What :meth:`Checkpointer.restore_latest` restored; ``skipped``: the newer steps
    found corrupt (newest first)."""

    step: int
    state: TrainState
    meta: dict
    skipped: tuple[int, ...] = ()
