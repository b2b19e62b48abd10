"""A finished seed folder without arrays.npz is adopted by a multi-seed run: its arrays are
rebuilt from the saved per-run logs, equal to what the run would have written."""

import json
import os
import types

import numpy as np

from recapa_jax import files, pipeline
from recapa_jax.reporting.seeds import run_arrays


def _logs(rng, n=6, t=9, s=3):
    valid = np.arange(t)[None, :] < rng.integers(1, t + 1, size=(n, 1))
    return types.SimpleNamespace(
        valid=valid,
        success=rng.random(n) < 0.5,
        num_subgoals=rng.integers(1, s + 1, size=n),
        family=rng.integers(-1, 4, size=(n, s)),
        error_action=(rng.random((n, t)) < 0.2) & valid,
        error_subgoal=(rng.random((n, t)) < 0.1) & valid,
        subgoal=rng.integers(0, s, size=(n, t)),
        extras={"score": rng.random((n, t))},
    )


def _finished_folder(path, runs):
    rng = np.random.default_rng(0)
    logs = {}
    for regime, names in runs.items():
        for name in names:
            lg = _logs(rng)
            logs[regime, name] = lg
            flat = {f: getattr(lg, f) for f in vars(lg) if f != "extras"}
            flat.update({f"extras.{k}": v for k, v in lg.extras.items()})
            stem = name if regime == "clean" else f"{regime}__{name}"
            files.write_npz(os.path.join(path, f"logs_{stem}.npz"), flat)
    ledger = {r: {n: {"overrides": 0} for n in names} for r, names in runs.items()}
    with open(os.path.join(path, "metrics.json"), "w") as f:
        json.dump({"ledger": ledger}, f)
    return logs


def test_arrays_rebuilt_from_the_saved_logs(tmp_path):
    runs = {"clean": ["correction_off", "correction_on"], "injection": ["correction_on"]}
    logs = _finished_folder(str(tmp_path), runs)
    assert pipeline._rebuild_arrays(str(tmp_path))
    with np.load(tmp_path / "arrays.npz") as z:
        assert len(z.files) == 3 * 7
        for (regime, name), lg in logs.items():
            for k, v in run_arrays(lg).items():
                got = z[f"{regime}/{name}/{k}"]
                assert got.dtype == v.dtype and np.array_equal(got, v), (regime, name, k)


def test_a_missing_log_rebuilds_nothing(tmp_path):
    _finished_folder(str(tmp_path), {"clean": ["correction_off", "correction_on"]})
    os.remove(tmp_path / "logs_correction_on.npz")
    assert not pipeline._rebuild_arrays(str(tmp_path))
    assert not (tmp_path / "arrays.npz").exists()


def test_train_model_fine_tunes_on_policy_when_configured(monkeypatch):
    """Every caller of train_model (the main job and the ablation sweep) gets the
    on-policy fine-tuning of ``train.on_policy_rounds``: the sweep once trained the
    on-policy variant without it, so its table row equalled the full model's."""
    from recapa_jax.config import ExperimentConfig

    calls = []
    monkeypatch.setattr(pipeline, "train", lambda *a, **k: "trained")
    monkeypatch.setattr(
        pipeline, "on_policy_finetune", lambda cfg, r, eps, wd, echo: calls.append(r) or "tuned"
    )
    cfg = ExperimentConfig()
    assert pipeline.train_model(cfg, None, None) == "trained" and calls == []
    tuned = cfg.replace(train=cfg.train.replace(on_policy_rounds=1))
    assert pipeline.train_model(tuned, None, None) == "tuned" and calls == ["trained"]


def test_on_policy_config_freezes_the_policy_for_the_scores_and_not_for_dagger():
    """The two on-policy targets' fine-tuning: "scores" freezes the policy's modules and
    keeps only the ranking terms; "policy" (DAgger) trains every module by the stage-2
    loss as configured. Both: stage 2 only, on_policy_steps long, no validation."""
    from recapa_jax.config import ExperimentConfig

    cfg = ExperimentConfig()
    cfg = cfg.replace(train=cfg.train.replace(on_policy_rounds=2, on_policy_steps=40))
    scores = pipeline.on_policy_config(cfg)
    dagger = pipeline.on_policy_config(
        cfg.replace(train=cfg.train.replace(on_policy_target="policy"))
    )
    for ft in (scores, dagger):
        t = ft.train
        assert (t.stage1_steps, t.stage2_steps, t.val_fraction, t.on_policy_rounds) == (0, 40, 0, 0)
    assert set(pipeline.ON_POLICY_FROZEN) <= set(scores.train.frozen)
    assert not scores.loss.use_bc and scores.loss.alignment == "none"
    assert dagger.train.frozen == cfg.train.frozen and dagger.loss == cfg.loss
