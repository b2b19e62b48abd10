"""Checkpoint faults are one line, and a run gets past the ones it can: a corrupt newest
checkpoint -> the newest intact one, with a warning; all corrupt -> one-line error; stray
folders under checkpoints/ are ignored; a full disk while saving names the step folder.
Every test damages a copy of the session's finished run (no training of its own except
the one resume from an older step)."""

import errno
import json
import os
import shutil

import jax
import numpy as np
import pytest
from train_helpers import default_cfg

from recapa_jax import errors as E
from recapa_jax.train import (
    CheckpointCorruptError,
    Checkpointer,
    CheckpointMismatchError,
    load_checkpoint,
    train,
)
from recapa_jax.train.checkpoint import inspect_checkpoints

LAST, OLDER, OLDEST = 500, 450, 400  # the default run keeps 3 checkpoints, every 50 steps


@pytest.fixture()
def run_copy(default_run, tmp_path):
    """A copy of the finished default run's workdir (checkpoints only)."""
    dst = tmp_path / "run"
    shutil.copytree(os.path.join(default_run[1], "checkpoints"), dst / "checkpoints")
    return str(dst)


def _step_dir(workdir, step):
    return os.path.join(workdir, "checkpoints", str(step))


def _truncate_arrays(workdir, step):
    """Cut every array data file of ``step`` to half its length (a disk that filled up)."""
    data = os.path.join(_step_dir(workdir, step), "state", "ocdbt.process_0", "d")
    files = [os.path.join(data, f) for f in os.listdir(data)]
    assert files
    for path in files:
        with open(path, "r+b") as fh:
            fh.truncate(os.path.getsize(path) // 2)


def _garble_meta(workdir, step):
    path = os.path.join(_step_dir(workdir, step), "meta", "metadata")
    with open(path, "r+b") as fh:
        fh.seek(os.path.getsize(path) // 2)
        fh.write(b"\x00\xff garbage \x00")


def _one_line(msg):
    assert "\n" not in msg and len(msg) < 1000, msg
    return msg


@pytest.mark.slow
def test_corrupt_latest_checkpoint_falls_back_to_the_newest_intact_one(run_copy):
    cfg = default_cfg()
    _truncate_arrays(run_copy, LAST)
    ckpt = Checkpointer(os.path.join(run_copy, "checkpoints"), cfg.to_dict(), create=False)
    assert ckpt.manager.latest_step() == LAST  # finalised: only reading its arrays finds the fault
    ckpt.close()
    # the structure of step 500 is complete, so it is what a folder check reports
    assert inspect_checkpoints(os.path.join(run_copy, "checkpoints")).latest_step == LAST
    with pytest.warns(E.RunWarning) as record:
        state = load_checkpoint(cfg, run_copy)
    assert int(state.step) == OLDER
    (w,) = [r for r in record if issubclass(r.category, E.RunWarning)]
    msg = _one_line(str(w.message))
    assert f"step {LAST} " in msg and "corrupt" in msg and "cannot be read" in msg
    assert msg.endswith(f"resuming from step {OLDER}, the newest intact checkpoint")
    assert os.path.isdir(_step_dir(run_copy, LAST))  # loading moves nothing
    # an explicit step does not fall back
    with pytest.raises(CheckpointCorruptError, match=f"step {LAST} is corrupt"):
        load_checkpoint(cfg, run_copy, step=LAST)


@pytest.mark.slow
def test_train_resumes_from_the_older_intact_checkpoint(default_run, synthetic, run_copy):
    cfg = default_cfg()
    _truncate_arrays(run_copy, LAST)
    with pytest.warns(E.RunWarning, match=f"resuming from step {OLDER}"):
        result = train(cfg, synthetic["train"], neg_fn=synthetic["neg_fn"], workdir=run_copy)
    assert [s for s, _ in result.history] == list(range(OLDER, LAST))
    # the same final parameters as the uninterrupted run (per-step keys: fold_in(key, s))
    final = default_run[0].state.params
    for a, b in zip(jax.tree.leaves(result.state.params), jax.tree.leaves(final), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    names = os.listdir(os.path.join(run_copy, "checkpoints"))
    assert [n for n in names if n.startswith(f".corrupt-{LAST}-")]  # kept, aside
    assert int(load_checkpoint(cfg, run_copy).step) == LAST  # saved again, intact


@pytest.mark.slow
def test_no_intact_checkpoint_is_one_line(run_copy, capsys):
    cfg = default_cfg()
    _truncate_arrays(run_copy, LAST)
    _garble_meta(run_copy, OLDER)
    os.unlink(os.path.join(_step_dir(run_copy, OLDEST), "state", "_METADATA"))
    with pytest.raises(CheckpointCorruptError) as info:
        load_checkpoint(cfg, run_copy)
    msg = _one_line(str(info.value))
    assert msg.startswith("no intact checkpoint in ")
    for step in (LAST, OLDER, OLDEST):
        assert f"step {step}: " in msg
    assert "cannot read its metadata" in msg and "state/_METADATA" in msg
    assert "--out" in msg and "--overwrite" in msg
    assert E.run_cli(lambda argv: load_checkpoint(cfg, run_copy), []) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: no intact checkpoint in ")


@pytest.mark.slow
def test_stray_entries_under_checkpoints_are_ignored(run_copy):
    cfg = default_cfg()
    ckpt_dir = os.path.join(run_copy, "checkpoints")
    os.mkdir(os.path.join(ckpt_dir, "9999"))  # numeric, but no orbax checkpoint
    os.mkdir(os.path.join(ckpt_dir, "notes"))
    with open(os.path.join(ckpt_dir, "123"), "w") as f:
        f.write("a file")
    os.mkdir(os.path.join(ckpt_dir, "600.orbax-checkpoint-tmp"))  # unfinished save: silent
    with pytest.warns(E.RunWarning) as record:
        ckpt = Checkpointer(ckpt_dir, cfg.to_dict(), create=False)
    (w,) = [r for r in record if issubclass(r.category, E.RunWarning)]
    msg = _one_line(str(w.message))
    assert "123 (not a folder)" in msg and "notes (not a step number)" in msg
    assert "9999 (a numeric folder without orbax's commit_success.txt)" in msg
    assert "orbax-checkpoint-tmp" not in msg
    assert ckpt.manager.latest_step() == LAST and ckpt.all_steps() == [OLDEST, OLDER, LAST]
    ckpt.close()
    assert inspect_checkpoints(ckpt_dir).stray == ("123", "9999", "notes")
    with pytest.warns(E.RunWarning, match="not checkpoints"):
        assert int(load_checkpoint(cfg, run_copy).step) == LAST
    assert os.path.isdir(os.path.join(ckpt_dir, "9999"))  # ignored, not deleted


@pytest.mark.slow
def test_saving_over_a_stray_folder_and_onto_a_full_disk(run_copy, monkeypatch, capsys):
    cfg = default_cfg()
    state = load_checkpoint(cfg, run_copy)
    ckpt_dir = os.path.join(run_copy, "checkpoints")
    os.mkdir(os.path.join(ckpt_dir, "550"))
    with pytest.warns(E.RunWarning):
        ckpt = Checkpointer(ckpt_dir, cfg.to_dict(), every=50, keep=5)
    with pytest.warns(E.RunWarning, match="moved .*550 .not a checkpoint"):
        ckpt.save(550, state)
    ckpt.wait()
    assert (
        ckpt.manager.latest_step() == 550 and ckpt.restore(550, state)[1]["step"] == 550
    )  # intact
    assert [n for n in os.listdir(ckpt_dir) if n.startswith(".stray-550-")]

    def full_disk(*a, **k):  # TensorStore's way of saying it: an errno inside a message
        raise ValueError(
            'Error writing local file "/x/d/abc": [Errno 28] No space left on device '
            '[source locations="tensorstore/kvstore/file/file_key_value_store.cc:400"]'
        )

    monkeypatch.setattr(ckpt.manager, "save", full_disk)
    with pytest.raises(OSError) as info:
        ckpt.save(600, state)
    assert info.value.errno == errno.ENOSPC
    assert info.value.filename == os.path.join(ckpt_dir, "600")

    def main(argv):
        ckpt.save(600, state)

    assert E.run_cli(main, []) == 1
    assert capsys.readouterr().err == (
        f"error: no space left on device while saving a checkpoint to {ckpt_dir}/600\n"
    )
    monkeypatch.undo()
    ckpt.close()


@pytest.mark.slow
def test_mismatched_config_is_one_line_with_the_ways_on(run_copy):
    cfg = default_cfg()
    lr = cfg.train.learning_rate
    other = cfg.replace(train=cfg.train.replace(learning_rate=lr * 10, batch_size=8))
    with pytest.raises(CheckpointMismatchError) as info:
        load_checkpoint(other, run_copy)
    msg = _one_line(str(info.value))
    assert f"train.learning_rate ({lr!r} -> {lr * 10!r})" in msg
    assert "train.batch_size (" in msg
    assert "--out" in msg and "--overwrite" in msg
    meta = json.load(open(os.path.join(_step_dir(run_copy, LAST), "meta", "metadata")))
    assert len(meta["content_fingerprint"]) == 64
    # the stages after stage 2 do not change its checkpoint: a run adding them resumes it,
    # as does one whose checkpoint predates their newest fields
    later = cfg.replace(train=cfg.train.replace(on_policy_rounds=2, on_policy_target="policy"))
    assert load_checkpoint(later, run_copy).step == LAST
    meta["config"]["train"].pop("on_policy_target")
    json.dump(meta, open(os.path.join(_step_dir(run_copy, LAST), "meta", "metadata"), "w"))
    assert load_checkpoint(cfg, run_copy).step == LAST
