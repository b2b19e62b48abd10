"""Checkpoints over orbax's ``CheckpointManager`` (every N steps, keep K, atomic saves): a
step folder holds the ``state`` item and a ``meta`` JSON item (the run's config and a content
fingerprint: orbax reads flipped bytes back without an error). Every fault is one line: a
config differing beyond ``RESUME_SAFE_FIELDS`` and ``LATER_STAGE_FIELDS`` is refused;
damaged arrays or metadata make a step corrupt, and :meth:`Checkpointer.restore_latest`
names it in one warning line and takes the newest intact step (per-step keys are
``fold_in(key, step)``: only time is lost). orbax takes any numeric folder for a step; here
only those holding orbax's ``commit_success.txt`` are, others are ignored with a warning. A
disk fault while saving is its ``OSError``."""

from __future__ import annotations

import collections
import contextlib
import datetime
import hashlib
import json
import os

import jax
import numpy as np
import orbax.checkpoint as ocp

from recapa_jax import errors as E
from recapa_jax.train.config import LATER_STAGE_FIELDS, RESUME_SAFE_FIELDS
from recapa_jax.train.sharding import to_host
from recapa_jax.train.state import TrainState

FORMAT_VERSION = 1
ITEMS = ("state", "meta")
CORRUPT_PREFIX, STRAY_PREFIX = ".corrupt-", ".stray-"
FINALIZED_MARKER = ocp.path.atomicity.COMMIT_SUCCESS_FILE  # in finished step folders
_COMMIT_FILE = ocp.path.atomicity.CommitFileTemporaryPath
_STEPS = ocp.step.standard_name_format(temporary_path_cls=_COMMIT_FILE)


class CheckpointError(E.RunError):
    """A checkpoint that cannot be used (one line)."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint written by another configuration."""


class CheckpointCorruptError(CheckpointError):
    """A checkpoint step that cannot be read; ``step`` and ``reason`` say which and why."""

    def __init__(self, message: str, step: int | None = None, reason: str = ""):
        super().__init__(message)
        self.step, self.reason = step, reason or message


def content_fingerprint(tree) -> str:
    """SHA-256 over (path, dtype, shape, bytes) of every leaf, in sorted path order."""
    h, path = hashlib.sha256(), lambda p: jax.tree_util.keystr(p, simple=True, separator="/")
    for name, a in sorted((path(p), a) for p, a in jax.tree_util.tree_leaves_with_path(tree)):
        a = np.ascontiguousarray(to_host(a))
        h.update(f"{name}\0{a.dtype}{a.shape}".encode() + a.tobytes())
    return h.hexdigest()


def entry_kind(directory: str, name: str) -> str:
    """``"step"``, ``"skip"`` (unfinished save, hidden name) or why it is not a step."""
    path = os.path.join(directory, name)
    if name.startswith(".") or ocp.path.atomicity.TMP_DIR_SUFFIX in name:
        return "skip"
    if not os.path.isdir(path):
        return "not a folder"
    if not (name.isdigit() and str(int(name)) == name):
        return "not a step number"
    if not os.path.isfile(os.path.join(path, FINALIZED_MARKER)):
        return f"a numeric folder without orbax's {FINALIZED_MARKER}"
    return "step"


def read_meta_file(step_dir: str) -> dict:
    """The ``meta`` item of a step folder (read as JSON). Raises OSError or ValueError."""
    with open(os.path.join(step_dir, "meta", "metadata")) as f:
        meta = json.load(f)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
        raise ValueError(f"metadata of another format: {meta!r:.120}")
    if "content_fingerprint" not in meta:
        raise ValueError("metadata without a content fingerprint (an older recapa_jax's)")
    return meta


# inspect_checkpoints: finalised steps (ascending), the newest complete one, ignored entries
CheckpointScan = collections.namedtuple("CheckpointScan", "steps latest_step stray")


def inspect_checkpoints(directory: str) -> CheckpointScan:
    """A checkpoints folder at a glance, without orbax and writing nothing."""
    names = sorted(os.listdir(directory)) if os.path.isdir(directory) else []
    kinds = {n: entry_kind(directory, n) for n in names}
    steps = sorted(int(n) for n, k in kinds.items() if k == "step")

    def complete(step: int) -> bool:  # finalised by orbax, with readable metadata
        with contextlib.suppress(OSError, ValueError):
            return bool(read_meta_file(os.path.join(directory, str(step))))
        return False

    stray = tuple(n for n, k in kinds.items() if k not in ("step", "skip"))
    return CheckpointScan(tuple(steps), next(filter(complete, reversed(steps)), None), stray)


def _reason(err: BaseException, limit: int = 200) -> str:
    """One short clause for what failed (TensorStore messages carry a spec dump: cut)."""
    text = str(err).split(" See full TensorStore details")[0]
    return E.one_line(f"{type(err).__name__}: {text}", limit).removesuffix(":")


@contextlib.contextmanager
def _disk_faults(path: str, operation: str):
    """An orbax error with an OS fault (a full disk) behind it -> that OSError at ``path``."""
    try:
        yield
    except Exception as err:
        if (os_err := E.find_os_error(err)) is None or not os_err.errno:
            raise
        raise E.with_path(OSError(os_err.errno, os_err.strerror), path, operation) from err


# what Checkpointer.restore_latest restored; skipped: the corrupt newer steps, newest first
Restored = collections.namedtuple("Restored", "step state meta skipped")


class Checkpointer:
    """:class:`TrainState` under ``directory``, saved every ``every`` steps (0: when asked),
    checked against ``config_dict`` (``TrainingConfig.to_dict()``; None: not checked)."""

    def __init__(self, directory, config_dict, every=0, keep=3, *, create=True):
        self.directory = os.path.abspath(directory)
        self.config_dict = config_dict
        if stray := inspect_checkpoints(self.directory).stray:
            listed = ", ".join(f"{n} ({entry_kind(self.directory, n)})" for n in stray[:5])
            more = f" and {len(stray) - 5} more" if len(stray) > 5 else ""
            E.warn(f"ignoring entries of {self.directory} that are not checkpoints: {listed}{more}")
        cm = ocp.checkpoint_managers
        policy = cm.FixedIntervalPolicy(every) if every > 0 else cm.SpecificStepsPolicy(())
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=create, step_name_format=_STEPS, save_decision_policy=policy
        )
        with _disk_faults(self.directory, "creating the checkpoints folder"):
            self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=ITEMS)

    def save(self, step: int, state: TrainState, extra: dict | None = None) -> None:
        tree = state.as_dict()
        meta = {"format": FORMAT_VERSION, "step": int(step), "config": self.config_dict}
        meta.update(content_fingerprint=content_fingerprint(tree), extra=extra or {})
        if os.path.lexists(self._dir(step)) and entry_kind(self.directory, str(step)) != "step":
            (aside,) = self.move_aside([step], STRAY_PREFIX)
            E.warn(f"moved {self._dir(step)} (not a checkpoint) to {aside} to save step {step}")
        items = ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta))
        with _disk_faults(self._dir(step), "saving a checkpoint to"):
            self.manager.save(step, args=items, force=True)

    def wait(self) -> None:
        with _disk_faults(self.directory, "saving a checkpoint to"):
            self.manager.wait_until_finished()

    def close(self) -> None:
        self.wait()
        self.manager.close()

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def _dir(self, name) -> str:
        return os.path.join(self.directory, str(name))

    def _corrupt(self, step: int, reason: str) -> CheckpointCorruptError:
        msg = f"checkpoint {self.directory} step {step} is corrupt: {reason}"
        return CheckpointCorruptError(msg, step, reason)

    def read_meta(self, step: int) -> dict:
        try:
            return read_meta_file(self._dir(step))
        except (OSError, ValueError) as err:
            raise self._corrupt(step, f"cannot read its metadata ({_reason(err)})") from err

    def check_config(self, meta: dict, step: int) -> None:
        left_out = dict.fromkeys((*RESUME_SAFE_FIELDS, *LATER_STAGE_FIELDS))
        same = lambda d: dict(d, train=dict(d["train"], **left_out))
        diffs = self.config_dict and E.diff_fields(same(meta["config"]), same(self.config_dict))
        if diffs:
            raise CheckpointMismatchError(
                f"checkpoint {self.directory} step {step} was written by another "
                f"configuration (checkpoint -> this run: {E.format_diffs(diffs)}): {E.WAYS_ON}"
            )

    def restore(self, step: int, target: TrainState) -> tuple[TrainState, dict]:
        """Restore ``step`` into the structure, shapes and shardings of ``target``."""
        meta = self.read_meta(step)
        self.check_config(meta, step)
        args = ocp.args.StandardRestore(target.as_dict())  # its shapes, dtypes and shardings
        try:
            tree = self.manager.restore(step, args=ocp.args.Composite(state=args))["state"]
        except Exception as err:  # a lost tree description is a generic pytree error
            read = next((e for e in E.exception_chain(err) if "Error reading" in str(e)), err)
            why = f"its state cannot be read ({_reason(read)})"
            if not os.path.isfile(os.path.join(self._dir(step), "state", "_METADATA")):
                why = "state/_METADATA is missing"
            raise self._corrupt(step, why) from err
        if content_fingerprint(tree) != meta["content_fingerprint"]:
            raise self._corrupt(step, "its arrays differ from what was saved (damaged data files)")
        return TrainState(**tree), meta

    def restore_latest(self, make_target, *, move_aside_corrupt=False, min_step=1):
        """:class:`Restored`: the newest intact step >= ``min_step`` in ``make_target(step)``
        (None: no step); corrupt newer ones: ONE warning line (moved aside if asked)."""
        corrupt: list[CheckpointCorruptError] = []
        for step in reversed([s for s in self.all_steps() if s >= min_step]):
            try:
                self.check_config(self.read_meta(step), step)  # before building anything
                state, meta = self.restore(step, make_target(step))
            except CheckpointCorruptError as err:
                corrupt.append(err)
                continue
            skipped = tuple(e.step for e in corrupt)
            if corrupt:
                moved = self.move_aside(skipped) if move_aside_corrupt else []
                faults = "; ".join(f"step {e.step}: {e.reason}" for e in corrupt)
                faults += f"; moved to {', '.join(moved)}" if moved else ""
                which = f"step{'s' * (len(skipped) > 1)} {', '.join(map(str, skipped))}"
                tail = f"resuming from step {step}, the newest intact checkpoint"
                E.warn(f"checkpoint {which} in {self.directory} corrupt ({faults}); {tail}")
            return Restored(step, state, meta, skipped)
        if corrupt:
            faults = "; ".join(f"step {e.step}: {E.one_line(e.reason, 160)}" for e in corrupt[:3])
            faults += f"; and {len(corrupt) - 3} more" if len(corrupt) > 3 else ""
            msg = f"no intact checkpoint in {self.directory} ({faults}): {E.WAYS_ON}"
            raise CheckpointCorruptError(msg, corrupt[0].step, faults)

    def move_aside(self, steps, prefix: str = CORRUPT_PREFIX) -> list[str]:
        """Rename step folders to ``<prefix><step>-<time>`` (kept, hidden) -> the new names."""
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
        moved = [(s, f"{prefix}{s}-{stamp}") for s in steps if os.path.lexists(self._dir(s))]
        for step, name in moved:
            os.rename(self._dir(step), self._dir(name))
        self.manager.reload()
        return [name for _, name in moved]
