"""The ablation sweep end to end (experiments.ablations -> recapa_jax.sweep ->
recapa_jax.reporting.ablations): the CLI, one CPU-sized run with resumability, the
aggregation over seeds and the report. The registry itself: tests/test_variants.py."""

import json
import os

import pytest

from experiments import ablations
from recapa_jax.config import tiny_preset
from recapa_jax.reporting import ablations as report
from recapa_jax.reporting.seeds import aggregate, t_interval


def test_cli_rejects_unknown_names_before_any_work(tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as e:
        ablations.main(["--variants", "hpcc_full,bogus", "--out", str(out)])
    assert e.value.code == 2
    assert "bogus" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit):
        ablations.main(["--seeds", "0", "--out", str(out)])
    with pytest.raises(SystemExit) as e:
        ablations.main(["--help"])
    assert e.value.code == 0
    assert "levels" in capsys.readouterr().out


def test_t_interval():
    d = t_interval([0.5, 0.7, None, 0.6])
    assert d["n"] == 3 and d["mean"] == pytest.approx(0.6)
    # t_{0.975, 2} = 4.303, s = 0.1
    assert d["ci"][1] - d["mean"] == pytest.approx(4.3027 * 0.1 / 3**0.5, rel=1e-3)
    assert t_interval([0.4])["ci"] == [None, None]
    assert t_interval([None])["mean"] is None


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
        "--eval-episodes",
        "4",
    ]
    assert ablations.main(argv) == 0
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


def _fake_run(seed, sr):
    ci = {"value": sr, "ci": [sr - 0.1, sr + 0.1]}
    lv = {
        "epr": {str(k): {"value": 0.1 * k * sr} for k in range(1, 11)},
        "auc_pac": {"5": {"value": 0.5 + sr}},
    }
    return {
        "seed": seed,
        "success": {"overall": ci, "by_horizon": {"1": ci, "2": ci}},
        "metrics": {"action": lv, "subgoal": lv},
    }


def test_aggregate_tables_and_plots_over_seeds(tmp_path):
    summary = {
        "hpcc_full": aggregate([_fake_run(0, 0.6), _fake_run(1, 0.8)]),
        "flat_head": aggregate([_fake_run(0, 0.2), _fake_run(1, 0.3)]),
    }
    a = summary["hpcc_full"]
    assert a["success_rate"]["mean"] == pytest.approx(0.7) and a["success_rate"]["n"] == 2
    assert a["epr_action"]["10"]["mean"] == pytest.approx(0.7)
    assert a["auc_pac5_subgoal"]["ci"][0] < 1.2 < a["auc_pac5_subgoal"]["ci"][1]
    per_variant = {
        "hpcc_full": [_fake_run(0, 0.6), _fake_run(1, 0.8)],
        "flat_head": [_fake_run(0, 0.2), _fake_run(1, 0.3)],
    }
    text = report.write_report(
        str(tmp_path), per_variant, ["flat_head", "hpcc_full"], tiny_preset(), 2
    )
    rows = [ln for ln in text.splitlines() if ln.startswith(("| FlatHead", "| HPCC"))]
    assert [r.split(" | ")[0] for r in rows] == ["| FlatHead", "| HPCC-Full"]
    assert "0.700 [" in rows[1]
    for name in ("tables.md", "summary.json", "sr_vs_horizon_levels.png", "epr_vs_k_levels.png"):
        assert os.path.getsize(os.path.join(tmp_path, name)) > 0
