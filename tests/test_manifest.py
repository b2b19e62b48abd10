"""A results folder's identity: same manifest -> resume, another -> refuse (one line, folder
untouched), no manifest but results -> refuse, --overwrite -> the old contents move aside;
unusable --out paths are one-line errors before anything is written."""

import hashlib
import json
import os

import pytest

from recapa_jax import errors as E
from recapa_jax import manifest as M


def _config(**changes):
    cfg = {
        "data": {"demos": 1280, "chunk": 64},
        "train": {"learning_rate": 1e-3, "seed": 0, "stage2_phases": [[100, ["a"]]]},
        "env": {"min_horizon": 1, "max_horizon": 3},
        "eval": {"episodes": 256},
        "seed": 0,
    }
    for key, value in changes.items():
        section, _, name = key.partition("__")
        if name:
            cfg[section][name] = value
        else:
            cfg[section] = value
    return cfg


def _manifest(**changes):
    return M.build_manifest("experiments.train_mjx", _config(**changes))


def _snapshot(folder):
    """{relative path: sha256 or 'dir'} of everything under ``folder``."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for d in dirs:
            out[os.path.relpath(os.path.join(root, d), folder)] = "dir"
        for f in files:
            path = os.path.join(root, f)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def _finished_run(folder, manifest):
    """A folder as a finished run leaves it (manifest, results, fake checkpoint steps)."""
    os.makedirs(folder, exist_ok=True)
    M.write_manifest(folder, manifest)
    (folder / "config.json").write_text(json.dumps(manifest["config"]))
    (folder / "metrics.json").write_text('{"sr": 0.5}')
    (folder / "demos.npz").write_bytes(b"PK\x03\x04 not really")
    for step in (450, 500):
        step_dir = folder / "checkpoints" / str(step)
        (step_dir / "state").mkdir(parents=True)
        (step_dir / "meta").mkdir()
        (step_dir / "commit_success.txt").write_text("done")
        meta = {"format": 1, "step": step, "content_fingerprint": "0" * 64}
        (step_dir / "meta" / "metadata").write_text(json.dumps(meta))
    (folder / "checkpoints" / "9999").mkdir()  # stray: not an orbax checkpoint
    return folder


def test_manifest_fields_and_identity():
    m = _manifest()
    assert set(m) == {*M.IDENTITY_KEYS, "volatile_fields", "identity", "info"}
    assert m["entry_point"] == "experiments.train_mjx" and m["config"] == _config()
    assert set(m["packages"]) == set(M.PACKAGES)
    assert m["packages"]["jax"] and m["packages"]["recapa-jax"]
    core = {k: m[k] for k in M.IDENTITY_KEYS}
    canonical = json.dumps(core, sort_keys=True, separators=(",", ":"))
    assert m["identity"] == hashlib.sha256(canonical.encode()).hexdigest()
    # the time it was written is not identity; the config is, and so is `extra`
    other = _manifest()
    other["info"]["written_at"] = "1999-01-01T00:00:00+00:00"
    assert M.identity_of(other) == m["identity"]
    assert _manifest(data__demos=640)["identity"] != m["identity"]
    assert M.build_manifest("x", _config(), {"platform": "gpu"})["extra"] == {"platform": "gpu"}
    missing = M.package_versions(("jax", "no-such-package-recapa"))
    assert missing["no-such-package-recapa"] is None


def test_fresh_folder(tmp_path):
    out = tmp_path / "new" / "run"
    state = M.check_folder(str(out), _manifest())
    assert state.state == "fresh" and not state.resume and state.checkpoint_step is None
    assert out.is_dir() and os.listdir(out) == []  # created, nothing written
    # an empty folder, or one holding only litter of earlier runs, is fresh too
    (out / ".replaced-20260101-000000").mkdir()
    (out / ".metrics.json.abc123.tmp").write_text("half")
    assert M.check_folder(str(out), _manifest()).state == "fresh"
    path = M.write_manifest(str(out), _manifest())
    assert json.load(open(path))["identity"] == _manifest()["identity"]
    assert not [n for n in os.listdir(out) if n.startswith(".manifest")]  # no temp file left


def test_identical_manifest_resumes_and_reports_the_checkpoint(tmp_path):
    out = _finished_run(tmp_path / "run", _manifest())
    before = _snapshot(out)
    state = M.check_folder(str(out), _manifest())  # built again: another time, same identity
    assert state.resume and state.checkpoint_step == 500
    assert "config.json" in state.existing and "checkpoints" in state.existing
    assert state.describe() == f"resuming the results in {out} from checkpoint step 500"
    assert _snapshot(out) == before


def test_resume_reports_the_newest_complete_checkpoint(tmp_path):
    out = _finished_run(tmp_path / "run", _manifest())
    (out / "checkpoints" / "500" / "meta" / "metadata").write_text("{trunc")
    assert M.check_folder(str(out), _manifest()).checkpoint_step == 450


def test_differing_field_refuses_in_one_line_and_touches_nothing(tmp_path):
    out = _finished_run(tmp_path / "run", _manifest())
    before = _snapshot(out)
    with pytest.raises(E.ManifestMismatchError) as info:
        M.check_folder(str(out), _manifest(data__demos=640))
    msg = str(info.value)
    assert "\n" not in msg
    assert "data.demos (1280 -> 640)" in msg
    assert "--out" in msg and "--overwrite" in msg
    assert info.value.diffs == [("data.demos", 1280, 640)]
    assert _snapshot(out) == before  # byte for byte, no probe file either


def test_logging_and_checkpoint_cadence_are_not_identity(tmp_path):
    out = _finished_run(tmp_path / "run", _manifest())
    state = M.check_folder(str(out), _manifest(train__progress=False, train__log_every=7))
    assert state.resume
    with pytest.raises(E.ManifestMismatchError, match="train.learning_rate"):
        M.check_folder(str(out), _manifest(train__progress=False, train__learning_rate=0.1))


def test_many_differing_fields_are_summarised(tmp_path):
    out = _finished_run(tmp_path / "run", _manifest())
    new = _manifest(
        data__demos=640,
        data__chunk=32,
        train__learning_rate=1e-2,
        train__seed=3,
        env__min_horizon=2,
        env__max_horizon=5,
        eval__episodes=64,
        seed=1,
    )
    with pytest.raises(E.ManifestMismatchError) as info:
        M.check_folder(str(out), new)
    msg = str(info.value)
    assert "8 fields differ" in msg and "and 2 more" in msg
    assert "data.chunk (64 -> 32), data.demos (1280 -> 640)" in msg


def test_package_version_is_identity(tmp_path):
    out = _finished_run(tmp_path / "run", _manifest())
    new = _manifest()
    new["packages"] = {**new["packages"], "jax": "0.11.2"}
    with pytest.raises(E.ManifestMismatchError, match=r"packages\.jax \('.*' -> '0\.11\.2'\)"):
        M.check_folder(str(out), new)


def test_results_without_a_manifest_are_refused(tmp_path):
    out = _finished_run(tmp_path / "old", _manifest())
    os.unlink(out / M.MANIFEST_NAME)  # a run from before manifests
    before = _snapshot(out)
    with pytest.raises(E.RunFolderError) as info:
        M.check_folder(str(out), _manifest())
    msg = str(info.value)
    assert "\n" not in msg and "config.json" in msg and "no manifest.json" in msg
    assert "--out" in msg and "--overwrite" in msg
    assert not isinstance(info.value, E.ManifestMismatchError)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(E.RunFolderError, match="is not empty"):
        M.check_folder(str(tmp_path / "other"), _manifest())
    assert _snapshot(out) == before


def test_unreadable_manifest_is_refused(tmp_path):
    out = _finished_run(tmp_path / "run", _manifest())
    (out / M.MANIFEST_NAME).write_text('{"config": ')
    with pytest.raises(E.RunFolderError, match="manifest.json cannot be read"):
        M.check_folder(str(out), _manifest())
    assert M.check_folder(str(out), _manifest(), overwrite=True).state == "replaced"


@pytest.mark.parametrize("same", [False, True])
def test_overwrite_moves_the_old_contents_aside(tmp_path, same):
    out = _finished_run(tmp_path / "run", _manifest())
    before = _snapshot(out)
    state = M.check_folder(str(out), _manifest() if same else _manifest(seed=1), overwrite=True)
    assert state.state == "replaced" and not state.resume
    aside = state.replaced_to
    assert os.path.dirname(aside) == str(out)
    assert os.path.basename(aside).startswith(".replaced-")
    assert os.listdir(out) == [os.path.basename(aside)]  # nothing else left, nothing deleted
    assert _snapshot(aside) == before
    assert "moved to" in state.describe()
    # a second replacement keeps the first one where it is
    M.write_manifest(str(out), _manifest(seed=1))
    second = M.check_folder(str(out), _manifest(seed=2), overwrite=True)
    assert second.replaced_to != aside and _snapshot(aside) == before


def test_out_is_a_file_or_under_a_file(tmp_path):
    f = tmp_path / "results.txt"
    f.write_text("not a folder")
    with pytest.raises(E.RunFolderError) as info:
        M.check_folder(str(f), _manifest())
    assert str(info.value) == f"cannot use {f} as the results folder: it is a file"
    with pytest.raises(E.RunFolderError) as info:
        M.check_folder(str(f / "run"), _manifest())
    assert str(info.value) == (
        f"cannot use {f / 'run'} as the results folder: {f} is a file, so no folder can be "
        "made under it"
    )
    assert f.read_text() == "not a folder"
    with pytest.raises(E.RunFolderError, match="empty"):
        M.check_folder("", _manifest())


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a chmod 555 folder anyway")
def test_read_only_folder_by_chmod(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(E.RunFolderError, match="not writable .permission denied"):
            M.check_folder(str(ro), _manifest())
        with pytest.raises(E.RunFolderError, match="not writable"):
            M.check_folder(str(ro / "sub"), _manifest())
    finally:
        ro.chmod(0o755)


@pytest.mark.parametrize("code, cause", [(13, "permission denied"), (30, "read-only file system")])
def test_unwritable_folder(tmp_path, monkeypatch, code, cause):
    # os.access and chmod say nothing as root: the check creates a temp file, so simulate
    # the kernel refusing it
    def refuse(*a, **k):
        raise OSError(code, os.strerror(code), str(tmp_path / "x"))

    monkeypatch.setattr(M.tempfile, "mkstemp", refuse)
    with pytest.raises(E.RunFolderError) as info:
        M.check_folder(str(tmp_path / "x"), _manifest())
    assert str(info.value) == (
        f"cannot use {tmp_path / 'x'} as the results folder: it is not writable ({cause})"
    )


def test_refusal_through_run_cli_is_one_line_exit_1(tmp_path, capsys):
    out = _finished_run(tmp_path / "run", _manifest())

    def main(argv):  # what an entry point does first
        M.check_folder(str(out), _manifest(data__demos=int(argv[0])))
        raise AssertionError("not reached")

    assert E.run_cli(main, ["640"]) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {out} holds results of another")


def test_resume_line_names_the_seed_folders_checkpoints():
    from recapa_jax.manifest import FolderState

    one = FolderState(path="out", state="resume", checkpoints={"checkpoints": 450})
    assert one.describe() == "resuming the results in out from checkpoint step 450"
    seeds = FolderState(
        path="out",
        state="resume",
        checkpoints={"checkpoints": None, "seed0/checkpoints": 1300, "seed1/checkpoints": None},
    )
    assert (
        seeds.describe() == "resuming the results in out from the checkpoints of seed0 (step 1300)"
    )
    none = FolderState(path="out", state="resume", checkpoints={"checkpoints": None})
    assert none.describe().endswith("(no checkpoint yet)")


def test_volatile_fields_are_left_out_of_every_seeds_config():
    def doc(progress, keys=("0", "1")):
        return {k: {"train": {"progress": progress, "lr": 1e-4}} for k in keys}

    quiet, loud = M.build_manifest("x", doc(False)), M.build_manifest("x", doc(True))
    assert M.identity_of(quiet) == M.identity_of(loud)
    # the ablations' manifest: {"base": config}
    base_quiet, base_loud = (M.build_manifest("x", doc(p, ("base",))) for p in (False, True))
    assert M.identity_of(base_quiet) == M.identity_of(base_loud)
    other = {**doc(True), "1": {"train": {"progress": True, "lr": 2e-4}}}
    assert M.identity_of(M.build_manifest("x", other)) != M.identity_of(loud)
