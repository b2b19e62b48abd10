"""A results folder's identity: ``<out>/manifest.json`` holds everything that determines
the folder's results, and a rerun into the folder resumes it or refuses, never mixes (the
entry points check it through :func:`recapa_jax.cli.claim_folder`).

The manifest (:func:`build_manifest`): the :data:`IDENTITY_KEYS` (the config, the
versions of :data:`PACKAGES`, ...), ``volatile_fields`` (:data:`VOLATILE_FIELDS`, kept
out of the identity), ``identity`` (their SHA-256) and ``info`` (provenance outside the
identity: time, Python, platform, git commit).

Decisions:

- **Package versions are identity**: another jax, flax, orbax, mujoco, ... may change the
  numbers, so an upgrade mismatches like a changed config field. Python's version, the
  platform and the git commit are ``info`` only (a local edit does not bump recapa-jax's
  version; making every commit an identity would refuse every folder after any change).
- **The device platform is not recorded** (no JAX call here: :func:`build_manifest` runs
  before ``jax.distributed.initialize``); pass it in ``extra`` to make it identity.
- **``overwrite=True`` never deletes**: the old contents move (``os.rename`` inside the
  folder, manifest first) to ``<out>/.replaced-<UTC time>/``, so a replacement
  interrupted half-way leaves a folder without a manifest, which the next run refuses.
  ``--overwrite`` starts over even when the manifest is identical (the way out of a
  folder whose checkpoints are all corrupt).
- **A non-empty folder without a manifest is refused**: its results cannot be checked.
- Nothing is written before the decision; then the folder is created if needed and a temp
  file created and removed in it proves it writable (``os.access`` says yes to a
  ``chmod 555`` folder as root).
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.metadata
import json
import os
import platform
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from recapa_jax.errors import (
    WAYS_ON,
    ManifestMismatchError,
    RunFolderError,
    describe_os_error,
    diff_fields,
    format_diffs,
)
from recapa_jax.files import json_default, write_json
from recapa_jax.train.checkpoint import inspect_checkpoints
from recapa_jax.train.config import RESUME_SAFE_FIELDS

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
# distribution names whose versions are part of a folder's identity
PACKAGES = tuple(
    "jax jaxlib flax optax ott-jax orbax-checkpoint mujoco mujoco-mjx brax numpy minigrid "
    "gymnasium recapa-jax".split()
)
IDENTITY_KEYS = ("manifest_version", "entry_point", "config", "packages", "extra")
# config fields (dotted, as in --set) that do not change a result: the training's
# logging and checkpoint cadence (the ones a checkpoint may resume under). Recorded in
# ``config``, left out of the identity and of the comparison.
VOLATILE_FIELDS = tuple(f"train.{f}" for f in RESUME_SAFE_FIELDS)
REPLACED_PREFIX = ".replaced-"
# names a run leaves that are not results: earlier replacements, temp files of atomic
# writes (recapa_jax.files) and of the writability probe
_PROBE_PREFIX = ".write-test-"
# files and folders an earlier run of an entry point may have written (to word the
# refusal of a folder without a manifest)
RESULT_NAMES = ("config.json", "metrics.json", "results.md", "demos.npz", "checkpoints", "tb")

FRESH, RESUME, REPLACED = "fresh", "resume", "replaced"


# ---- the document ---------------------------------------------------------------------
def package_versions(names=PACKAGES) -> dict:
    """{distribution: version or None when not installed}."""
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _plain(obj):
    """JSON round trip (tuples -> lists, NumPy scalars -> numbers) of ``obj``."""
    return json.loads(json.dumps(obj, default=json_default))


def _without(config, paths) -> dict:
    """``config`` without the dotted ``paths`` (a copy; missing paths are ignored)."""
    out = json.loads(json.dumps(config))
    for path in paths:
        *parents, leaf = path.split(".")
        node = out
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return out


def _identity_fields(manifest: dict, volatile=None) -> dict:
    volatile = manifest.get("volatile_fields", ()) if volatile is None else volatile
    core = {k: manifest.get(k) for k in IDENTITY_KEYS}
    config = core["config"] or {}
    # {seed: config} of --seeds N, or the ablations' {"base": config}
    if config and all(isinstance(c, dict) and "train" in c for c in config.values()):
        core["config"] = {k: _without(c, volatile) for k, c in config.items()}
    else:
        core["config"] = _without(config, volatile)
    return core


def identity_of(manifest: dict) -> str:
    """SHA-256 (hex) of the canonical JSON (sorted keys, no whitespace, ASCII) of the
    manifest's identity fields (the config without its ``volatile_fields``)."""
    text = json.dumps(_identity_fields(manifest), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _git_commit() -> str | None:
    cmd = ["git", "-C", os.path.dirname(os.path.abspath(__file__)), "rev-parse", "HEAD"]
    try:
        out = subprocess.check_output(cmd, stderr=subprocess.DEVNULL, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):  # no git, or not a clone
        return None
    return out.strip() or None


def build_manifest(
    entry_point: str,
    config: dict,
    extra: dict | None = None,
    volatile: tuple[str, ...] = VOLATILE_FIELDS,
) -> dict:
    """The manifest of a run of ``entry_point`` on ``config`` (``ExperimentConfig.to_dict()``,
    or {seed: config}); ``extra``: more identity fields; ``volatile``: dotted config
    fields kept out of the identity."""
    if not isinstance(config, dict):
        raise TypeError(f"config must be a dict (ExperimentConfig.to_dict()), got {config!r:.80}")
    doc = {
        "manifest_version": MANIFEST_VERSION,
        "entry_point": str(entry_point),
        "config": _plain(config),
        "packages": package_versions(),
        "extra": _plain(extra or {}),
        "volatile_fields": list(volatile),
    }
    doc["identity"] = identity_of(doc)
    doc["info"] = {
        "written_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "git_commit": _git_commit(),
    }
    return doc


def manifest_diffs(old: dict, new: dict) -> list[tuple[str, object, object]]:
    """[(field, old, new)] over the identity fields (``new``'s volatile fields left out);
    config fields are named as in ``--set`` (``data.demos``), the others with their
    section (``packages.jax``)."""
    volatile = new.get("volatile_fields", ())
    diffs = diff_fields(_identity_fields(old, volatile), _identity_fields(new, volatile))
    return [(p.removeprefix("config."), a, b) for p, a, b in diffs]


def read_manifest(out: str) -> dict | None:
    """``out/manifest.json``, or None when there is none. Raises RunFolderError when it is
    not a readable JSON object."""
    path = os.path.join(out, MANIFEST_NAME)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError) as err:
        cause = describe_os_error(err) if isinstance(err, OSError) else f"not JSON ({err})"
        raise RunFolderError(
            f"{path} cannot be read ({cause}), so the results in {out} cannot be checked: {WAYS_ON}"
        ) from err
    if not isinstance(doc, dict) or "config" not in doc:
        raise RunFolderError(f"{path} is not a manifest of this project: {WAYS_ON}")
    return doc


def write_manifest(out: str, manifest: dict) -> str:
    """Write ``out/manifest.json`` atomically (temp file + ``os.replace``) -> its path."""
    return write_json(os.path.join(out, MANIFEST_NAME), manifest)


# ---- the folder -----------------------------------------------------------------------
@dataclass(frozen=True)
class FolderState:
    """What :func:`check_folder` decided (``state``: fresh, resume or replaced), with on
    resume the ``existing`` entries and ``checkpoints``: {``checkpoints`` or
    ``*/checkpoints`` folder: newest complete step, or None}."""

    path: str
    state: str
    existing: tuple[str, ...] = ()
    checkpoints: dict = field(default_factory=dict)
    replaced_to: str | None = None

    @property
    def resume(self) -> bool:
        return self.state == RESUME

    @property
    def checkpoint_step(self) -> int | None:
        """The newest complete step under ``<out>/checkpoints`` (None: none)."""
        return self.checkpoints.get("checkpoints")

    def describe(self) -> str:
        """One line for the run's log."""
        if self.state == RESUME:
            step = self.checkpoint_step
            others = {k: v for k, v in self.checkpoints.items() if k != "checkpoints" and v}
            if step is not None:
                where = f"from checkpoint step {step}"
            elif others:  # a multi-seed folder: each seed<s>/ has its own checkpoints
                where = "from the checkpoints of " + ", ".join(
                    f"{os.path.dirname(k)} (step {v})" for k, v in sorted(others.items())
                )
            else:
                where = "(no checkpoint yet)"
            return f"resuming the results in {self.path} {where}"
        if self.state == REPLACED:
            return (
                f"starting over in {self.path}; its earlier contents moved to "
                f"{self.replaced_to} (delete it when no longer needed)"
            )
        return f"writing a new results folder {self.path}"


def _ignored(name: str) -> bool:
    prefixes = (REPLACED_PREFIX, _PROBE_PREFIX)
    return name.startswith(prefixes) or (name.startswith(".") and name.endswith(".tmp"))


def _fail(out: str, cause: str, err: BaseException | None = None):
    raise RunFolderError(f"cannot use {out} as the results folder: {cause}") from err


def validate_out(out: str) -> str:
    """Checks that need no write: ``out`` is not empty, not a file, not under a file.
    Returns its absolute path. Raises RunFolderError (one line)."""
    if not isinstance(out, str | os.PathLike) or not str(out).strip():
        raise RunFolderError("the results folder (--out) is empty")
    out = os.fspath(out)
    p = os.path.abspath(out)
    if os.path.lexists(p) and not os.path.exists(p):
        _fail(out, "it is a broken symbolic link")
    if os.path.exists(p) and not os.path.isdir(p):
        _fail(out, "it is a file" if os.path.isfile(p) else "it is not a folder")
    if not os.path.lexists(p):
        nearest = next(a for a in Path(p).parents if os.path.lexists(a))  # "/" at the latest
        if not nearest.is_dir():
            _fail(out, f"{nearest} is a file, so no folder can be made under it")
    return p


def _probe_writable(out: str, p: str) -> None:
    """Create ``p`` if needed and a temp file in it (removed), or raise RunFolderError."""
    try:
        os.makedirs(p, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=_PROBE_PREFIX, dir=p)
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        meaning = os.strerror(err.errno).lower() if err.errno else str(err)
        _fail(out, f"it is not writable ({meaning})", err)


def _entries(p: str) -> list[str]:
    """The names in folder ``p`` less those a run leaves that are not results."""
    if not os.path.isdir(p):
        return []
    return sorted(n for n in os.listdir(p) if not _ignored(n))


def _move_aside(p: str, names: list[str]) -> str:
    """Move ``names`` (manifest first) of folder ``p`` into ``p/.replaced-<time>/``."""
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    dest, i = os.path.join(p, REPLACED_PREFIX + stamp), 1
    while os.path.lexists(dest):
        i += 1
        dest = os.path.join(p, f"{REPLACED_PREFIX}{stamp}-{i}")
    os.mkdir(dest)
    for name in sorted(names, key=lambda n: n != MANIFEST_NAME):
        os.rename(os.path.join(p, name), os.path.join(dest, name))
    return dest


def _checkpoint_folders(p: str) -> dict:
    candidates = ["checkpoints"] + [os.path.join(n, "checkpoints") for n in _entries(p)]
    return {
        rel: inspect_checkpoints(os.path.join(p, rel)).latest_step
        for rel in candidates
        if os.path.isdir(os.path.join(p, rel))
    }


def check_folder(out: str, manifest: dict, overwrite: bool = False) -> FolderState:
    """Decide, before anything is written, what a run with ``manifest`` does with the
    results folder ``out``: fresh (empty or missing: created), resume (identical
    manifest) or replaced (``overwrite``: its contents moved aside). Raises
    :class:`RunFolderError` or :class:`ManifestMismatchError` (one line naming the
    differing fields and the two ways on), leaving the folder untouched."""
    p = validate_out(out)
    names = _entries(p)
    # with overwrite the old manifest does not matter, readable or not
    if not overwrite and MANIFEST_NAME in names and (old := read_manifest(p)) is not None:
        if diffs := manifest_diffs(old, manifest):
            n = len(diffs)
            raise ManifestMismatchError(
                f"{out} holds results of another configuration ({n} field"
                f"{'s differ' if n > 1 else ' differs'}, folder -> this run: "
                f"{format_diffs(diffs)}): {WAYS_ON}",
                path=p,
                diffs=diffs,
            )
        _probe_writable(out, p)
        return FolderState(p, RESUME, tuple(names), _checkpoint_folders(p))
    if names and not overwrite:  # and no manifest: a readable one was dealt with above
        ours = [n for n in names if n in RESULT_NAMES]
        what = (
            f"holds results of an earlier run ({', '.join(ours[:4])}) but no {MANIFEST_NAME}"
            if ours
            else f"is not empty ({', '.join(names[:3])}{', ...' if len(names) > 3 else ''}) "
            f"and holds no {MANIFEST_NAME}"
        )
        raise RunFolderError(f"{out} {what}, so its results cannot be checked: {WAYS_ON}")
    _probe_writable(out, p)
    if names:  # overwrite
        return FolderState(p, REPLACED, replaced_to=_move_aside(p, names))
    return FolderState(p, FRESH)
