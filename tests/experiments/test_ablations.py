"""The ablation sweep end to end (experiments.ablations -> recapa_jax.sweep ->
recapa_jax.reporting.ablations): the CLI, one CPU-sized run with resumability, the
aggregation over seeds and the report. The registry itself: tests/test_variants.py."""

import json
import os

import numpy as np
import pytest

from experiments import ablations
from recapa_jax.config import tiny_preset
from recapa_jax.reporting import ablations as report
from recapa_jax.reporting.seeds import aggregate

# one worker runs every test that compiles the tiny main job (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("main_job")


def test_cli_rejects_unknown_names_before_any_work(tmp_path, capsys):
    out = tmp_path / "never"
    assert ablations.main(["--variants", "hpcc_full,bogus", "--out", str(out)]) == 2
    assert "bogus" in capsys.readouterr().err
    assert not out.exists()
    assert ablations.main(["--seeds", "0", "--out", str(out)]) == 2
    assert (
        ablations.main(["--preset", "tiny", "--set", "eval.resamples=-5", "--out", str(out)]) == 2
    )
    assert "eval.resamples=-5" in capsys.readouterr().err
    assert not out.exists()
    assert ablations.main(["--help"]) == 0
    assert "levels" in capsys.readouterr().out


@pytest.mark.slow
def test_tiny_run_writes_reports_and_resumes(tmp_path, capsys):
    out = str(tmp_path / "abl")
    argv = [
        "--variants",
        "hpcc_full,only_pred",
        "--seeds",
        "1",
        "--preset",
        "tiny",
        "--out",
        out,
        "--quiet",
        "--resamples",
        "20",
        # the main job's 8 tasks: its compiled rollouts are reused (one worker runs both)
        "--eval-episodes",
        "8",
    ]
    assert ablations.main(argv) == 0
    # --quiet silences the training bar as well as the sweep's (the bar's rate: "step/s")
    assert "step/s" not in capsys.readouterr().err
    for f in (
        "config.json",
        "summary.json",
        "tables.md",
        "sr_vs_horizon_levels.png",
        "epr_vs_k_levels.png",
        "sr_vs_horizon_prediction.png",
        "epr_vs_k_prediction.png",
        "runs/hpcc_full_seed0.json",
        "runs/only_pred_seed0.json",
    ):
        assert os.path.getsize(os.path.join(out, f)) > 0, f
    with open(os.path.join(out, "runs", "only_pred_seed0.json")) as f:
        op = json.load(f)
    with open(os.path.join(out, "runs", "hpcc_full_seed0.json")) as f:
        full = json.load(f)
    assert not any(
        op["correction"][t] for t in ("use_action_tier", "use_subgoal_tier", "use_trajectory_tier")
    )
    assert full["correction"]["use_action_tier"] and op["trained_as"] == full["trained_as"]
    with open(os.path.join(out, "summary.json")) as f:
        summ = json.load(f)
    assert summ["groups"] == {"levels": ["hpcc_full"], "prediction": ["only_pred"]}
    sr = summ["variants"]["hpcc_full"]["success_rate"]["mean"]
    assert sr == full["success"]["overall"]["value"]
    text = open(os.path.join(out, "tables.md")).read()
    assert "HPCC-Full" in text and "Only Prediction (no refl)" in text and "AUC-PAC_5" in text
    # resumable: a second invocation recomputes nothing
    stamps = {
        n: os.path.getmtime(os.path.join(out, "runs", f"{n}_seed0.json"))
        for n in ("hpcc_full", "only_pred")
    }
    capsys.readouterr()
    assert ablations.main(argv) == 0
    assert "2 already done, 0 to run" in capsys.readouterr().out
    for n, t in stamps.items():
        assert os.path.getmtime(os.path.join(out, "runs", f"{n}_seed0.json")) == t


def _fake_arrays(seed, rate, n=40, t=12):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(4, t, n)
    valid = np.arange(t)[None] < lengths[:, None]
    return {
        "success": (rng.uniform(size=n) < rate).astype(np.uint8),
        "horizon": rng.integers(1, 3, n).astype(np.int32),
        "family": rng.integers(0, 6, n).astype(np.int32),
        "lengths": lengths.astype(np.int32),
        "error_action": ((rng.uniform(size=(n, t)) < 0.3) & valid).astype(np.uint8),
        "error_subgoal": ((rng.uniform(size=(n, t)) < 0.1) & valid).astype(np.uint8),
        "subgoal": np.zeros((n, t), np.int32),
    }


def test_aggregate_tables_and_plots_over_seeds(tmp_path):
    per_variant = {
        "hpcc_full": [{"seed": s, "arrays": _fake_arrays(s, 0.7)} for s in (0, 1)],
        "flat_head": [{"seed": s, "arrays": _fake_arrays(10 + s, 0.25)} for s in (0, 1)],
    }
    full = aggregate([r["arrays"] for r in per_variant["hpcc_full"]], [0, 1])
    sr = full["success_rate"]
    assert 0.0 <= sr["ci"][0] <= sr["mean"] <= sr["ci"][1] <= 1.0
    assert sr["method"] == "two_level_bootstrap" and sr["n_tasks"] == 80
    text = report.write_report(
        str(tmp_path), per_variant, ["flat_head", "hpcc_full"], tiny_preset(), 2
    )
    rows = [ln for ln in text.splitlines() if ln.startswith(("| FlatHead", "| HPCC"))]
    assert [r.split(" | ")[0] for r in rows] == ["| FlatHead", "| HPCC-Full"]
    with open(os.path.join(tmp_path, "summary.json")) as f:
        summ = json.load(f)
    diff = summ["variants"]["flat_head"]["sr_minus_reference"]
    assert diff["mean"] < 0 and diff["ci"][0] <= diff["mean"] <= diff["ci"][1]
    assert "sr_minus_reference" not in summ["variants"]["hpcc_full"]
    for name in ("tables.md", "summary.json", "sr_vs_horizon_levels.png", "epr_vs_k_levels.png"):
        assert os.path.getsize(os.path.join(tmp_path, name)) > 0


def test_hiro_interval_from_the_data_is_resolved_for_the_registrys_value():
    import dataclasses
    import types

    import numpy as np

    from recapa_jax import pipeline
    from recapa_jax import variants as V

    eps = types.SimpleNamespace(lengths=np.array([10, 14]), num_subgoals=np.array([2, 2]))
    cc = dataclasses.replace(tiny_preset().correction, fixed_subgoal_interval=V.HIRO_FROM_DATA)
    assert pipeline.resolve_correction(cc, eps).fixed_subgoal_interval == 6  # 24 / 4
