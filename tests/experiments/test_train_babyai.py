"""The main job on BabyAI end to end (tiny preset): every output written, the results
folder readable back (demos.npz through recapa_jax.data.demos.load_demos), the
evaluation's numbers consistent with its logs; the entry point's argument checks."""

import json
import os

import numpy as np
import pytest

from experiments import train_babyai
from recapa_jax import pipeline

EXPECTED = [
    "config.json",
    "demos.npz",
    "metrics.json",
    "results.md",
    "success_vs_horizon.png",
    "epr_pac_vs_k.png",
    "pac_vs_length.png",
    "correction_trace.png",
    "success_by_regime.png",
    "logs_correction_on.npz",
    "logs_correction_off.npz",
    "steps_correction_on.jsonl",
    "steps_correction_off.jsonl",
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("train_babyai"))
    rc = train_babyai.main(
        ["--preset", "babyai_tiny", "--out", out, "--quiet", "--resamples", "20"]
    )
    assert rc == 0
    return out


@pytest.mark.slow
def test_every_output_is_written(run_dir):
    for name in EXPECTED:
        path = os.path.join(run_dir, name)
        assert os.path.exists(path) and os.path.getsize(path) > 0, name
    assert os.path.isdir(os.path.join(run_dir, "checkpoints"))


@pytest.mark.slow
def test_results_are_consistent_and_readable_back(run_dir):
    with open(os.path.join(run_dir, "metrics.json")) as f:
        rep = json.load(f)
    with open(os.path.join(run_dir, "config.json")) as f:
        conf = json.load(f)
    assert conf["suite"] == "babyai" and conf["env"]["level"] == "BabyAI-GoToSeq-v0"
    assert rep["oracle_demo_success"] == 1.0  # bot failures and cut episodes are dropped
    clean = rep["success"]["clean"]
    assert set(clean) == {"correction_on", "correction_off"}
    for name, summ in clean.items():
        logs = np.load(os.path.join(run_dir, f"logs_{name}.npz"))
        assert summ["overall"]["n"] == 8
        assert summ["overall"]["value"] == pytest.approx(logs["success"].mean())
        assert summ["steps"] == int(logs["valid"].sum())
        assert summ["by_template"]["held_out"]["value"] is None
    on = np.load(os.path.join(run_dir, "logs_correction_on.npz"))
    assert on["extras.decision_ok"].shape == (*on["valid"].shape, 3)
    run = pipeline.load_run(run_dir)
    assert run.config.suite == "babyai"
    assert run.train_episodes.obs.shape[-1] == 150
    text = open(os.path.join(run_dir, "results.md")).read()
    assert "correction_on" in text and "SR, goto" in text
    # the subgoal switch tried on the policy's own calibration rollouts: under the
    # verifier's exact markers a similarity switch can only run ahead, so it goes off
    chk = rep["switch_check"]["clean"]
    assert chk["checked"]  # the tiny run's calibration keeps a switch to check
    assert chk["tasks"] == 16 and chk["caught_up"] == 0 and not chk["kept"]
    assert chk["premature"] == chk["switches"]
    assert conf["correction_by_regime"]["clean"]["switch_threshold"] == float("-inf")
    assert "Subgoal switch, regime `clean`" in text


def test_refuses_a_household_preset_and_a_bad_level(capsys, tmp_path):
    assert train_babyai.main(["--preset", "tiny", "--out", str(tmp_path / "a")]) == 2
    bad = ["--preset", "babyai_tiny", "--level", "BabyAI-GoToSeqq-v0", "--out", str(tmp_path)]
    assert train_babyai.main(bad) == 2
    assert os.listdir(tmp_path) == []  # refused before anything is written
    err = capsys.readouterr().err
    assert "not a BabyAI preset" in err and "BabyAI-GoToSeqq-v0" in err


def test_level_and_out_defaults():
    args = train_babyai.parse_args(["--level", "BabyAI-SynthSeq-v0"])
    assert args.preset == "babyai" and args.level == "BabyAI-SynthSeq-v0"
