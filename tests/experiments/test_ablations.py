"""The ablation registry (recapa_jax.variants) and its runner (experiments.ablations).

Training-side checks of the variants live elsewhere and are not repeated here:
zero gradient of switched-off losses (tests/losses/test_total.py), zero updates of
frozen groups (tests/train/test_train_misc.py), the Separate-* stage orders and
frozen sets (test_every_variant_is_a_valid_config), the module tree per variant
(tests/models/test_model_api.py). Here: completeness, that each spec changes only
what its name says (training config and inference correction), the CLI, and one
CPU-sized run of the command with resumability.
"""

import json
import os

import pytest

from experiments import ablations
from recapa_jax import variants as V
from recapa_jax.inference import CorrectionConfig
from recapa_jax.train.config import get_config

# every name of the issue -> (group, paper row label)
ISSUE = {
    "wo_hpcc": ("levels", "w/o-HPCC"),
    "hpcc_as": ("levels", "HPCC-AS"),
    "hpcc_at": ("levels", "HPCC-AT"),
    "hpcc_st": ("levels", "HPCC-ST"),
    "hpcc_full": ("levels", "HPCC-Full"),
    "wo_subgoal_level": ("levels", "w/o Subgoal-Level"),
    "wo_trajectory_level": ("levels", "w/o Trajectory-Level"),
    "flat_head": ("levels", "FlatHead"),
    "wo_alignment": ("alignment", "w/o-Alignment"),
    "sinkhorn_only": ("alignment", "Sinkhorn"),
    "score_field_only": ("alignment", "Score-field"),
    "kl_score_field": ("alignment", "KL + score-field"),
    "alignment_full": ("alignment", "Alignment-Full"),
    "separate_bottomup": ("coupling", "Separate-BottomUp"),
    "separate_topdown": ("coupling", "Separate-TopDown"),
    "separate_parallel": ("coupling", "Separate-Parallel"),
    "frozen_traj_level": ("coupling", "Frozen Traj-Level"),
    "joint": ("coupling", "ReCAPA (joint)"),
    "wo_pred_and_refl": ("prediction", "w/o pred and refl"),
    "only_pred": ("prediction", "Only Prediction (no refl)"),
    "only_refl": ("prediction", "Only Reflection (no pred)"),
    "full_hpcc": ("prediction", "Full HPCC (pred + refl)"),
    "ppo": ("baselines", "PPO"),
    "hiro": ("baselines", "HIRO"),
}

# what each name says it changes: training fields, and correction fields
TIERS = {"use_action_tier", "use_subgoal_tier", "use_trajectory_tier"}
TRAIN_DIFF = {
    "wo_hpcc": {
        "model.use_subgoal_level",
        "model.use_trajectory_level",
        "loss.alignment",
        "loss.use_prediction",
    },
    "hpcc_as": {"model.use_trajectory_level", "loss.alignment"},
    "wo_trajectory_level": {"model.use_trajectory_level", "loss.alignment"},
    "hpcc_at": {"model.use_subgoal_level"},
    "wo_subgoal_level": {"model.use_subgoal_level"},
    "hpcc_st": {"model.use_action_level"},
    "flat_head": {
        "model.flat_head",
        "model.use_subgoal_level",
        "model.use_trajectory_level",
        "loss.alignment",
        "loss.use_prediction",
    },
    "wo_alignment": {"loss.alignment", "loss.use_score"},
    "sinkhorn_only": {"loss.use_score"},
    "score_field_only": {"loss.alignment"},
    "kl_score_field": {"loss.alignment"},
    "separate_bottomup": {"train.stage2_phases"},
    "separate_topdown": {"train.stage2_phases"},
    "separate_parallel": {"model.stop_gradient_between_levels"},
    "frozen_traj_level": {"train.frozen"},
    "wo_pred_and_refl": {"loss.use_prediction"},
    "only_refl": {"loss.use_prediction"},
}
CORRECTION_DIFF = {
    "only_pred": TIERS,
    "wo_pred_and_refl": TIERS,
    "hiro": TIERS | {"fixed_subgoal_interval"},
}


def test_registry_is_complete_and_grouped():
    for name, (group, label) in ISSUE.items():
        spec = V.get(name)
        assert (spec.group, spec.label) == (group, label), name
        assert name in V.GROUPS[group]
    assert set(V.GROUPS) == {"levels", "alignment", "coupling", "prediction", "baselines"}
    listed = [n for names in V.GROUPS.values() for n in names]
    assert sorted(listed) == sorted(V.SPECS) and len(listed) == len(set(listed))
    assert V.get("ppo").kind == "ppo" and V.get("ppo").train_variant is None
    assert all(s.kind == "recapa" for n, s in V.SPECS.items() if n != "ppo")


@pytest.mark.parametrize("name", sorted(V.SPECS))
def test_each_spec_changes_only_what_its_name_says(name):
    spec, cfg = V.get(name), get_config()
    assert set(V.config_diff(spec, cfg)) == TRAIN_DIFF.get(name, set())
    assert set(V.correction_diff(spec)) == CORRECTION_DIFF.get(name, set())
    cc = spec.correction(CorrectionConfig())
    if name in CORRECTION_DIFF:  # the inference side: correction off / open loop
        assert not cc.any_tier
    assert (cc.fixed_subgoal_interval > 0) == (name == "hiro")


def test_values_of_the_changes():
    cfg = get_config()
    d = V.config_diff(V.get("wo_alignment"), cfg)
    assert d["loss.alignment"][1] == "none" and d["loss.use_score"][1] is False
    assert V.config_diff(V.get("kl_score_field"), cfg)["loss.alignment"][1] == "kl"
    assert V.config_diff(V.get("frozen_traj_level"), cfg)["train.frozen"][1] == ("trajectory",)
    for n in ("only_refl", "wo_pred_and_refl"):
        assert V.config_diff(V.get(n), cfg)["loss.use_prediction"][1] is False
    # Only Prediction trains exactly the full model (shared), evaluates without correction
    full, only_pred = V.get("hpcc_full"), V.get("only_pred")
    assert V.training_key(full, cfg) == V.training_key(only_pred, cfg)
    cc = CorrectionConfig()
    assert V.equivalence_key(full, cfg, cc) != V.equivalence_key(only_pred, cfg, cc)
    assert V.equivalence_key(full, cfg, cc) == V.equivalence_key(V.get("joint"), cfg, cc)
    # Only Reflection keeps the correction of the full run
    assert V.get("only_refl").correction(cc) == cc
    assert V.hiro_correction(cc, 7).fixed_subgoal_interval == 7


def test_resolve_selection():
    assert V.resolve("all") == list(V.SPECS)
    assert V.resolve("coupling") == V.GROUPS["coupling"]
    assert V.resolve("only_pred,levels,only_pred")[-1] == "only_pred"
    with pytest.raises(ValueError, match=r"unknown variant\(s\) \['nope'\]"):
        V.resolve("hpcc_full,nope")
    with pytest.raises(ValueError, match="kind"):
        V.VariantSpec("x", "X", "levels", "full", kind="dqn")
    with pytest.raises(ValueError, match="train_variant"):
        V.VariantSpec("x", "X", "levels", "no_such_variant")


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
    d = ablations.t_interval([0.5, 0.7, None, 0.6])
    assert d["n"] == 3 and d["mean"] == pytest.approx(0.6)
    # t_{0.975, 2} = 4.303, s = 0.1
    assert d["ci"][1] - d["mean"] == pytest.approx(4.3027 * 0.1 / 3**0.5, rel=1e-3)
    assert ablations.t_interval([0.4])["ci"] == [None, None]
    assert ablations.t_interval([None])["mean"] is None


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
        "hpcc_full": ablations.aggregate([_fake_run(0, 0.6), _fake_run(1, 0.8)]),
        "flat_head": ablations.aggregate([_fake_run(0, 0.2), _fake_run(1, 0.3)]),
    }
    a = summary["hpcc_full"]
    assert a["success_rate"]["mean"] == pytest.approx(0.7) and a["success_rate"]["n"] == 2
    assert a["epr_action"]["10"]["mean"] == pytest.approx(0.7)
    assert a["auc_pac5_subgoal"]["ci"][0] < 1.2 < a["auc_pac5_subgoal"]["ci"][1]
    groups = {"levels": ["flat_head", "hpcc_full"]}
    text = ablations.write_tables(str(tmp_path / "t.md"), groups, summary, ["note"])
    rows = [ln for ln in text.splitlines() if ln.startswith(("| FlatHead", "| HPCC"))]
    assert [r.split(" | ")[0] for r in rows] == ["| FlatHead", "| HPCC-Full"]
    assert "0.700 [" in rows[1]
    for p in ablations.plot_group(str(tmp_path), "levels", groups["levels"], summary):
        assert os.path.getsize(p) > 0
