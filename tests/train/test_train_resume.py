"""A run killed mid-way and resumed repeats exactly the losses of an uninterrupted run;
a corrupt or mismatched checkpoint is a clear error."""

import os
import shutil

import numpy as np
import pytest
from train_helpers import default_cfg

from recapa_jax.train import (
    CheckpointCorruptError,
    CheckpointError,
    CheckpointMismatchError,
    load_checkpoint,
    train,
)


@pytest.mark.slow
def test_killed_and_resumed_run_repeats_the_losses(default_run, synthetic, tmp_path):
    reference = dict(default_run[0].history)
    cfg = default_cfg()
    workdir = str(tmp_path / "killed")
    kwargs = dict(neg_fn=synthetic["neg_fn"], workdir=workdir)
    # killed at 110: the last checkpoint is at 100, the stage-1 -> stage-2 boundary
    first = train(cfg, synthetic["train"], stop_after=110, **kwargs)
    assert first.stopped_early and [s for s, _ in first.history] == list(range(110))
    # resumed from 100 (fresh stage-2 optimiser), killed again at 160 (checkpoint at 150)
    second = train(cfg, synthetic["train"], stop_after=160, **kwargs)
    assert [s for s, _ in second.history] == list(range(100, 160))
    # resumed mid-phase from 150, with the stage-2 optimiser state restored
    third = train(
        cfg.replace(train=cfg.train.replace(log_every=7)),
        synthetic["train"],
        stop_after=170,
        **kwargs,
    )
    assert [s for s, _ in third.history] == list(range(150, 170))
    for run in (first, second, third):
        for step, metrics in run.history:
            assert metrics == reference[step], f"step {step} differs after resuming"


@pytest.fixture()
def checkpoint_copy(default_run, tmp_path):
    src = os.path.join(default_run[1], "checkpoints")
    dst = tmp_path / "copy"
    shutil.copytree(src, dst / "checkpoints")
    return str(dst)


@pytest.mark.slow
def test_checkpoint_restores_the_final_params(default_run, checkpoint_copy):
    state = load_checkpoint(default_cfg(), checkpoint_copy)
    assert int(state.step) == default_cfg().train.total_steps
    final = default_run[0].state.params
    for a, b in zip(
        np.asarray(state.params["params"]["action_head"]["mlp"]["Dense_0"]["kernel"]),
        np.asarray(final["params"]["action_head"]["mlp"]["Dense_0"]["kernel"]),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_mismatched_config_is_an_error(checkpoint_copy):
    cfg = default_cfg()
    other = cfg.replace(train=cfg.train.replace(learning_rate=1e-2))
    with pytest.raises(CheckpointMismatchError, match="train.learning_rate"):
        load_checkpoint(other, checkpoint_copy)
    wider = cfg.replace(model=cfg.model.replace(d_model=32))
    with pytest.raises(CheckpointMismatchError, match="model.d_model"):
        load_checkpoint(wider, checkpoint_copy)


def _array_files(step_dir):
    out = []
    for root, _, files in os.walk(os.path.join(step_dir, "state")):
        for f in files:
            path = os.path.join(root, f)
            if os.path.getsize(path) > 256 and "metadata" not in f and not f.endswith(".json"):
                out.append(path)
    return sorted(out, key=os.path.getsize)


@pytest.mark.slow
def test_corrupt_checkpoint_is_an_error(checkpoint_copy):
    cfg = default_cfg()
    step_dir = os.path.join(checkpoint_copy, "checkpoints", "500")
    files = _array_files(step_dir)
    assert files, os.listdir(os.path.join(step_dir, "state"))
    with open(files[-1], "r+b") as fh:  # flip bytes in the middle of the largest array file
        fh.seek(os.path.getsize(files[-1]) // 2)
        chunk = fh.read(64)
        fh.seek(os.path.getsize(files[-1]) // 2)
        fh.write(bytes(b ^ 0x5A for b in chunk))
    with pytest.raises(CheckpointCorruptError, match="step 500"):
        load_checkpoint(cfg, checkpoint_copy, step=500)
    # an intact older checkpoint still loads
    assert int(load_checkpoint(cfg, checkpoint_copy, step=450).step) == 450
    # missing metadata
    shutil.rmtree(os.path.join(checkpoint_copy, "checkpoints", "450", "meta"))
    with pytest.raises(CheckpointError, match="step 450"):
        load_checkpoint(cfg, checkpoint_copy, step=450)


def test_missing_checkpoint_is_an_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(default_cfg(), str(tmp_path))
