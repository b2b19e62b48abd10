"""Validation in stage 2: epochs arithmetic, early stopping on a scripted validation
curve (the best params are returned), a killed + resumed validating run equal to an
uninterrupted one, the pipeline's validation split and train_model end to end (the tiny
one-phase run of preempt_worker.py: its compiled programs)."""

import json
import math
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from preempt_worker import CFG, SC

from recapa_jax import pipeline
from recapa_jax.config import ExperimentConfig
from recapa_jax.data.synthetic import make_synthetic_episodes, simple_hard_negatives
from recapa_jax.train import TrainConfig, load_checkpoint, loop, offline_accuracies, train

# stops after the 4th validation (2 without improvement), the best is the 2nd
VALUES = [0.1, 0.3, 0.2, 0.2]
VCFG = CFG.replace(
    train=CFG.train.replace(val_fraction=0.25, val_every=1, patience=2, checkpoint_every=3)
)


def test_epochs_arithmetic_and_config_checks():
    eps = make_synthetic_episodes(16, SC, seed=3)
    valid = int(np.asarray(eps.valid).sum())
    spe = loop.steps_per_epoch(eps, CFG.train)
    assert spe == math.ceil(valid / CFG.train.batch_size)
    assert loop.resolve_epochs(CFG, eps) == CFG  # stage2_epochs = 0: stage2_steps
    tc = CFG.train.replace(stage2_epochs=1.5)
    resolved = loop.resolve_epochs(CFG.replace(train=tc), eps).train
    assert resolved.stage2_steps == math.ceil(1.5 * spe) and resolved.stage2_epochs == 1.5
    with pytest.raises(ValueError, match="stage2_epochs"):
        TrainConfig(stage2_epochs=2, stage2_phases=((10, ()),))
    with pytest.raises(ValueError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)
    with pytest.raises(ValueError, match="needs a val_fn"):
        train(VCFG, eps)


class Scripted:
    """A val_fn returning ``VALUES[start:]`` in turn, keeping a host copy of each params."""

    def __init__(self, start=0):
        self.values, self.seen = iter(VALUES[start:]), []

    def __call__(self, params):
        self.seen.append(jax.device_get(params))
        return next(self.values)


def _run(val_fn, **kw):
    eps = make_synthetic_episodes(16, SC, seed=3)
    return train(VCFG, eps, neg_fn=simple_hard_negatives(SC.num_actions), val_fn=val_fn, **kw)


@pytest.fixture(scope="module")
def uninterrupted():
    val_fn = Scripted()
    return _run(val_fn), val_fn


@pytest.mark.slow
def test_patience_stops_the_run_and_the_best_params_are_returned(uninterrupted):
    result, val_fn = uninterrupted
    pr = result.progress
    assert [s for s, _ in result.history] == [0, 1, 2, 3]  # of 8 steps
    assert pr.val_curve == tuple(zip([1, 2, 3, 4], VALUES, strict=True))
    assert pr.best_step == pr.flattened_at == 2 and pr.stopped_by_patience
    assert pr.steps == 4 and pr.epochs == 4 / pr.steps_per_epoch
    assert pr.best_epoch == 2 / pr.steps_per_epoch
    jax.tree.map(np.testing.assert_array_equal, result.params, val_fn.seen[1])


@pytest.mark.slow
def test_killed_and_resumed_validating_run_equals_the_uninterrupted_one(uninterrupted, tmp_path):
    reference, ref_fn = uninterrupted
    workdir = str(tmp_path / "run")
    # killed before step 3: checkpoint at 3 with the curve of 3 validations, best at 2
    killed = _run(Scripted(), workdir=workdir, stop_after=3)
    assert killed.stopped_early and killed.progress.val_curve == reference.progress.val_curve[:3]
    resumed = _run(Scripted(start=3), workdir=workdir)
    assert resumed.history == reference.history[3:]
    assert resumed.progress == reference.progress
    jax.tree.map(np.testing.assert_array_equal, resumed.params, ref_fn.seen[1])
    # rerun after patience ran out: no step, no validation, the same best params
    again = _run(lambda p: pytest.fail("validated again"), workdir=workdir)
    assert again.history == [] and again.progress == reference.progress
    jax.tree.map(np.testing.assert_array_equal, again.params, ref_fn.seen[1])
    best = load_checkpoint(VCFG, workdir, best=True)
    assert int(best.step) == 4  # the last checkpoint's step, with the best params
    jax.tree.map(np.testing.assert_array_equal, best.params, ref_fn.seen[1])
    last = load_checkpoint(VCFG, workdir).params
    jax.tree.map(np.testing.assert_array_equal, last, ref_fn.seen[3])


# ---- the pipeline: the validation split, training end to end -------------------------


def test_validation_split_is_by_episode_disjoint_and_seeded():
    eps = make_synthetic_episodes(16, SC, seed=3)
    eps = eps.replace(horizon=np.arange(16))  # the episode's id
    tc = TrainConfig(val_fraction=0.25)
    fit, val = pipeline.validation_split(eps, tc)
    ids = lambda e: list(np.asarray(e.horizon))
    assert len(ids(val)) == 4 and sorted(ids(fit) + ids(val)) == list(range(16))
    assert ids(fit) == sorted(ids(fit)) and ids(val) == sorted(ids(val))  # demo order kept
    np.testing.assert_array_equal(fit.obs, np.asarray(eps.obs)[ids(fit)])
    assert ids(pipeline.validation_split(eps, tc)[1]) == ids(val)
    assert ids(pipeline.validation_split(eps, tc.replace(seed=1))[1]) != ids(val)
    off = pipeline.validation_split(eps, TrainConfig())  # val_fraction 0
    assert off[0] is eps and off[1] is None


@pytest.mark.slow
def test_prepare_model_validates_on_held_out_episodes_and_loads_the_best(tmp_path, monkeypatch):
    monkeypatch.setattr(
        pipeline.suites,
        "get",
        lambda name: SimpleNamespace(neg_fn=simple_hard_negatives(SC.num_actions)),
    )
    tc = VCFG.train.replace(val_every=4, patience=0, checkpoint_every=4)
    cfg = ExperimentConfig(model=VCFG.model, train=tc)
    eps = make_synthetic_episodes(16, SC, seed=3)
    fit, val = pipeline.validation_split(eps, tc)
    held = make_synthetic_episodes(4, SC, seed=4)
    lines = []
    tm = pipeline.prepare_model(cfg, "main", eps, held, None, str(tmp_path), lines.append)
    result, pr = tm.result, tm.result.progress
    assert any("validation flattened at step" in line for line in lines)
    assert json.loads(json.dumps(pr.to_dict()))["val_curve"] == [list(p) for p in pr.val_curve]
    assert pr.steps_per_epoch == loop.steps_per_epoch(fit, tc) != loop.steps_per_epoch(eps, tc)
    assert [s for s, _ in pr.val_curve] == [4, 8] and not pr.stopped_by_patience
    best = offline_accuracies(result.params, result.model, val, max_anchors=2048)["bc_acc"]
    assert dict(pr.val_curve)[pr.best_step] == best
    loaded = pipeline.trained_params(cfg, eps, str(tmp_path))
    jax.tree.map(np.testing.assert_array_equal, loaded, result.params)
