"""The main job end to end on the tiny preset: every output, numbers recomputable, the
key numbers pinned (they must not change under refactoring), the evaluation runner
compiled once for every parameter set, the probe reading the run's checkpoint."""

import json
import os

import numpy as np
import pytest

from experiments import train_mjx
from recapa_jax import metrics as M

# one worker runs every test that compiles the tiny main job (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("main_job")

EXPECTED = [
    "config.json",
    "demos.npz",
    "metrics.json",
    "results.md",
    "success_vs_horizon.png",
    "epr_pac_vs_k.png",
    "pac_vs_length.png",
    "correction_trace.png",
    "logs_correction_on.npz",
    "logs_correction_off.npz",
    "steps_correction_on.jsonl",
    "steps_correction_off.jsonl",
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("train_mjx"))
    rc = train_mjx.main(["--preset", "tiny", "--out", out, "--quiet", "--resamples", "100"])
    assert rc == 0
    return out


@pytest.mark.slow
def test_every_output_is_written(run_dir):
    for name in EXPECTED:
        path = os.path.join(run_dir, name)
        assert os.path.exists(path) and os.path.getsize(path) > 0, name
    assert os.path.isdir(os.path.join(run_dir, "checkpoints"))


@pytest.mark.slow
def test_key_numbers_are_pinned(run_dir):
    # Measured on this preset with the calibrated correction (issue 14). The tiny preset
    # trains 12 steps, so its policy is poor and calibration switches the action and
    # trajectory tiers off; what matters is that refactors leave these numbers alone.
    with open(os.path.join(run_dir, "metrics.json")) as f:
        rep = json.load(f)
    clean = rep["success"]["clean"]
    off, on = clean["correction_off"], clean["correction_on"]
    offline = rep["offline"]["main"]
    assert rep["oracle_demo_success"] == 1.0
    assert offline["num_windows"] == 21
    assert offline["subgoal_acc"] == pytest.approx(12 / 21, abs=2 / 21)
    assert offline["bc_acc"] <= 2 / 21
    for s in (off, on):
        assert s["overall"]["value"] == 0.0 and s["steps"] == 184
    assert off["decisions"]["plain"] == 184 and off["decisions"]["non_top1"] == 0
    cal = rep["calibration"]["main"]
    assert cal["calibrated"] and cal["steps"] == 982
    assert cal["action"]["breaks"] <= cal["action"]["budget"]
    assert on["decisions"]["non_top1"] <= 8


@pytest.mark.slow
def test_evaluation_compiles_once_for_every_parameter_set(run_dir):
    import jax

    from recapa_jax import pipeline, suites

    run = pipeline.load_run(run_dir)
    cfg = run.config
    suite = suites.get(cfg.suite)
    other = jax.tree.map(lambda x: x * 0.5, run.params)
    evaluator = suite.evaluator(cfg, run.model, cfg.correction.off())
    a = evaluator(run.params, suite.eval_tasks(cfg))
    b = evaluator(other, suite.eval_tasks(cfg))
    # the main job already ran this program on these tasks: no new trace
    assert evaluator.trace_count() == 1
    c = pipeline.evaluate(cfg, run.model, other, cfg.correction.off())
    assert evaluator.trace_count() == 1
    np.testing.assert_array_equal(b.executed, c.executed)
    assert a.executed.shape == b.executed.shape
    assert (a.extras["align_subgoal"] != b.extras["align_subgoal"]).any()


@pytest.mark.slow
def test_chunked_evaluation_equals_one_call(run_dir, monkeypatch):
    from recapa_jax import pipeline
    from recapa_jax.suites import household

    run = pipeline.load_run(run_dir)
    cfg, cc = run.config, run.config.correction.off()
    whole = pipeline.evaluate(cfg, run.model, run.params, cc)
    monkeypatch.setattr(household, "CPU_CHUNK", 4)  # 8 tasks -> two calls of 4
    chunked = pipeline.evaluate(cfg, run.model, run.params, cc)
    for name in ("executed", "valid", "success", "error_action", "subgoal"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name), name)


@pytest.mark.slow
def test_reported_numbers_recompute_from_saved_logs(run_dir):
    with open(os.path.join(run_dir, "metrics.json")) as f:
        rep = json.load(f)
    for name in ("correction_on", "correction_off"):
        logs = np.load(os.path.join(run_dir, f"logs_{name}.npz"))
        sr = float(logs["success"].mean())
        assert rep["success"]["clean"][name]["overall"]["value"] == pytest.approx(sr)
        seed = 0 if name == "correction_on" else 1
        res = M.metrics_from_log(
            os.path.join(run_dir, f"steps_{name}.jsonl"), n_resamples=100, seed=seed, warn=False
        )
        d = res.to_dict()
        for level in ("action", "subgoal"):
            for k, v in rep["metrics"]["clean"][name][level]["epr"].items():
                got = d[level]["epr"][k]["value"]
                if v["value"] is None:
                    assert got is None
                else:
                    assert got == pytest.approx(v["value"], abs=1e-9)


def test_bad_option_fails_before_any_work(tmp_path, capsys):
    out = tmp_path / "never"
    for argv in (
        ["--preset", "nope"],
        ["--preset", "tiny", "--correction", "top_k=0"],
        ["--preset", "tiny", "--eval-episodes", "1"],
        ["--preset", "tiny", "--resamples", "-5"],
        ["--preset", "tiny", "--set", "train.stage2_steps=abc"],
    ):
        assert train_mjx.main([*argv, "--out", str(out)]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err and err[-1].startswith(("error:", "usage:")) or "error:" in err[-1], err
        assert not out.exists(), argv
    # the override is named in the one-line message
    train_mjx.main(["--preset", "tiny", "--set", "train.stage2_steps=abc", "--out", str(out)])
    assert "train.stage2_steps=abc" in capsys.readouterr().err


def _hashes(folder):
    import hashlib

    out = {}
    for root, _, names in os.walk(folder):
        for n in names:
            p = os.path.join(root, n)
            with open(p, "rb") as f:
                out[os.path.relpath(p, folder)] = hashlib.sha256(f.read()).hexdigest()
    return out


@pytest.mark.slow
def test_rerun_with_another_setting_is_refused_and_leaves_the_folder_untouched(run_dir, capsys):
    before = _hashes(run_dir)
    for extra in (["--demos", "32"], ["--seed", "1"], ["--set", "train.stage2_steps=9"]):
        rc = train_mjx.main(["--preset", "tiny", "--out", run_dir, "--quiet", *extra])
        assert rc == 1, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--overwrite" in err[0] and "--out" in err[0], err
    assert _hashes(run_dir) == before


@pytest.mark.slow
def test_killed_run_resumes_and_matches_the_uninterrupted_one(run_dir, tmp_path):
    """kill -9 after training (a checkpoint exists), rerun: it resumes (no retraining) and
    its numbers equal the uninterrupted run's."""
    import signal
    import subprocess
    import sys
    import time

    out = str(tmp_path / "killed")
    argv = ["--preset", "tiny", "--out", out, "--quiet", "--resamples", "100"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.train_mjx", *argv],
        cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ckpt = os.path.join(out, "checkpoints")
    deadline = time.time() + 1800
    while time.time() < deadline and proc.poll() is None:
        if os.path.isdir(ckpt) and any(d.isdigit() for d in os.listdir(ckpt)):
            break
        time.sleep(1)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert train_mjx.main(argv) == 0
    with open(os.path.join(out, "metrics.json")) as f:
        resumed = json.load(f)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        reference = json.load(f)
    for d in (resumed, reference):
        d.pop("wall_seconds")
        d.pop("train_trace_counts")
    assert resumed == reference


@pytest.mark.slow
def test_tier_probe_reads_the_run(run_dir):
    from experiments import probe_tiers

    out = os.path.join(run_dir, "probe.json")
    assert probe_tiers.main(["--run", run_dir, "--anchors", "16", "--json", out]) == 0
    with open(out) as f:
        both = json.load(f)
    tiers, res = both["tiers"], both["trajectory_ranking"]
    for key in (
        "top1_is_expert",
        "action_sim_argmax_is_expert",
        "trajectory_argmax_is_expert",
        "own_prompt_beats_mismatched",
        "subgoal_window_acc",
        "paper_switch_premature_steps",
    ):
        assert 0.0 <= tiers[key] <= 1.0, key
    assert -1.0 <= tiers["nu_cosine_across_prompts"] <= 1.0
    assert 1 <= res["anchors"] <= 16 and res["top_k"] == 5 and res["chance"] == 0.2
    for key in ("expert_in_top_k", "top1_is_expert", "argmax_is_top1"):
        assert 0.0 <= res[key] <= 1.0, key
    assert 0.0 <= res["expert_mean_rank_0_based"] <= 4.0
    assert res["mean_candidate_spread"] >= 0.0
    fams = both["families"]
    logs = np.load(os.path.join(run_dir, "logs_correction_off.npz"))
    assert sum(d.get("eval_tasks", 0) for d in fams.values()) == logs["success"].shape[0]
    for d in fams.values():
        if "held_out_episodes" in d:
            assert 0.0 <= d["bc_acc"] <= 1.0
    pos = tiers["by_position"]
    assert pos["first_step"]["steps"] + pos["later_steps"]["steps"] == tiers["steps"]
    assert 0 < pos["first_step"]["steps"] <= pos["subgoal_first_step"]["steps"]
    first = both["rollout_first_errors"]
    assert first["failed_episodes"] == int((~logs["success"].astype(bool)).sum())
    assert sum(first["first_wrong_at_step"].values()) == first["failed_episodes"]
    assert probe_tiers.main(["--run", os.path.join(run_dir, "nope")]) == 2


@pytest.mark.slow
def test_on_policy_finetune_trains_the_scores_and_freezes_the_policy(run_dir):
    """The on-policy variant's fine-tuning (beyond the paper) on the tiny run: the
    policy's own episodes, labelled by the oracle, move the scores' parameters and leave
    the policy's (text and action encoders, action head) as they were."""
    import types

    import jax

    from recapa_jax import pipeline
    from recapa_jax.suites import household

    run = pipeline.load_run(run_dir)
    cfg = run.config.replace(
        # the rollouts on the evaluation's environment (its prompt templates): the 4-task
        # plain-policy program test_chunked_evaluation_equals_one_call compiled, not a new one
        env=household.eval_env_config(run.config),
        train=run.config.train.replace(on_policy_rounds=1, on_policy_episodes=4, on_policy_steps=3),
    )
    before = types.SimpleNamespace(model=run.model, params=run.params)
    after = pipeline.on_policy_finetune(cfg, before, run.train_episodes, None, lambda s: None)
    old, new = run.params["params"], after.params["params"]

    def unchanged(name):
        same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), old[name], new[name])
        return all(jax.tree.leaves(same))

    frozen = [name for name in pipeline.ON_POLICY_FROZEN if name in old]  # tiny: no look-up
    assert frozen
    for name in frozen:
        assert unchanged(name), name
    moved = [n for n in old if n not in pipeline.ON_POLICY_FROZEN and not unchanged(n)]
    assert moved, "no score parameter moved"


@pytest.mark.slow
def test_forward_stage_fits_the_head_alone_on_the_policys_branched_states(run_dir, tmp_path):
    """The forward stage (beyond the paper) on the tiny run's policy with a fresh forward
    head: the plain policy's rollouts of fresh training tasks are replayed and every
    visited state's top-K branched (kept and read back); the offline top-1 is the
    rollout's own; the head alone moves; the calibration then scores the action tier by
    the fitted head, fitted on the held-out policy states."""
    import dataclasses

    import jax

    from recapa_jax import calibration, pipeline
    from recapa_jax.models import recapa as rm

    run = pipeline.load_run(run_dir)
    model_cfg = dataclasses.replace(run.config.model, forward_head=True, forward_horizon=2)
    cfg = run.config.replace(
        model=model_cfg,
        train=run.config.train.replace(forward_tasks=4, forward_steps=20, progress=False),
        correction=dataclasses.replace(run.config.correction, action_score="forward"),
    )
    head = rm.init_params(jax.random.PRNGKey(0), model_cfg)["params"]["forward_head"]
    params = {**run.params, "params": {**run.params["params"], "forward_head": head}}
    fitted, rep, held = pipeline.fit_forward(cfg, model_cfg, params, workdir=str(tmp_path))
    # a resumed run reads the branched data back: the same fit without branching again
    again, rep2, _ = pipeline.fit_forward(cfg, model_cfg, params, workdir=str(tmp_path))
    same = jax.tree.map(np.array_equal, fitted, again)
    assert all(jax.tree.leaves(same)) and rep2["states"] == rep["states"]
    assert rep["tasks"] == 4 and rep["states"] > 0 and rep["horizon"] == 2
    assert rep["candidates"] == cfg.correction.top_k and rep["top1_matches_rollout"] == 1.0
    for name in params["params"]:
        same = jax.tree.map(np.array_equal, params["params"][name], fitted["params"][name])
        assert all(jax.tree.leaves(same)) == (name != "forward_head"), name
    eps = jax.tree.map(lambda x: x[:2], run.train_episodes)
    s = calibration.step_scores(fitted, model_cfg, eps, cfg.correction, with_state=True)
    want = rm.forward_progress(
        fitted,
        model_cfg,
        *(s[k] for k in ("feature", "prompt_pooled", "goal_pooled")),
        s["cands"],
        s["logits"],
    )
    np.testing.assert_allclose(s["sim"], np.asarray(want), rtol=1e-6, atol=1e-6)
    assert ((s["sim"] >= 0) & (s["sim"] <= 1)).all()
    # a forward-scored action tier is fitted on the held-out policy states, by the oracle
    cal = jax.tree.map(lambda x: x[:4], run.held_out_episodes)
    _, report = pipeline.fit_correction(cfg, model_cfg, fitted, cal, held)
    assert report["action"]["on"] == "policy states"
    assert report["action"]["steps"] == len(held["cands"])


@pytest.mark.slow
def test_switch_check_turns_a_switch_off_that_only_runs_ahead_of_exact_markers(run_dir):
    """Under exact markers a similarity switch can only run ahead of the true subgoal: on
    the policy's own calibration rollouts the check counts every switch premature, none
    caught up, and turns the switch off (8 calibration tasks: the evaluation's program)."""
    import dataclasses
    import math

    from recapa_jax import pipeline

    run = pipeline.load_run(run_dir)
    cfg = run.config.replace(data=dataclasses.replace(run.config.data, calibration=8))
    eager = dataclasses.replace(
        cfg.correction, switch_threshold=math.inf, switch_margin=0.0, switch_confirm=1
    )
    checked, rep = pipeline.check_switch_on_rollouts(cfg, run.model, run.params, eager, "clean")
    assert rep["checked"] and rep["regime"] == "clean" and rep["tasks"] == 8
    assert rep["switches"] > 0 and rep["caught_up"] == 0 and rep["premature"] == rep["switches"]
    assert not rep["kept"] and checked.switch_threshold == -math.inf
    assert dataclasses.replace(checked, switch_threshold=math.inf) == eager
    # nothing to check: not calibrated, or a switch that never fires
    for cc in (
        dataclasses.replace(eager, calibrate=False),
        dataclasses.replace(eager, switch_threshold=-math.inf),
    ):
        same, rep = pipeline.check_switch_on_rollouts(cfg, run.model, run.params, cc, "clean")
        assert same == cc and rep == {"checked": False}
    with open(os.path.join(run_dir, "metrics.json")) as f:
        assert set(json.load(f)["switch_check"]) == {"clean"}


@pytest.mark.slow
def test_override_check_rolls_out_the_correction_and_applies_its_verdict(run_dir):
    """The override tiers are rolled out as evaluated on the calibration tasks; the
    ledger's verdict keeps them or sets both gates to 0 (they never override)."""
    import dataclasses
    import math

    from recapa_jax import calibration, pipeline

    run = pipeline.load_run(run_dir)
    cfg = run.config.replace(data=dataclasses.replace(run.config.data, calibration=8))
    cc = dataclasses.replace(cfg.correction, action_gate=math.inf, trajectory_gate=math.inf)
    checked, rep = pipeline.check_overrides_on_rollouts(cfg, run.model, run.params, cc, "clean")
    assert rep["checked"] and rep["tasks"] == 8 and rep["steps"] > 0
    # the runner labels every logged candidate; the first is the policy's top-1
    logs = pipeline._calibration_rollouts(cfg, run.model, run.params, cc, "clean")
    ex = logs.extras
    assert ex["candidates_ok"].shape == ex["candidates"].shape == (8, logs.valid.shape[1], 5)
    np.testing.assert_array_equal(ex["candidates_ok"][..., 0], ex["decision_ok"][..., 0])
    # refitted on the plain policy's rollouts: the numbers the report names replace cc's
    refit = dataclasses.replace(cc, action_fit_on_rollouts=True)
    got, fit = pipeline.refit_action_on_rollouts(cfg, run.model, run.params, refit, "clean")
    assert fit["steps"] > 0 and all(getattr(got, k) == fit[k] for k in fit if hasattr(got, k))
    assert pipeline.refit_action_on_rollouts(cfg, run.model, run.params, cc, "clean") == (cc, None)
    keep, _ = calibration.fit_overrides_on_rollouts(rep, rep["steps"], cc.calibration_target)
    assert rep["kept"] == keep
    want = cc if keep else dataclasses.replace(cc, action_gate=0.0, trajectory_gate=0.0)
    assert checked == want
    for off in (
        dataclasses.replace(cc, calibrate=False),
        dataclasses.replace(cc, override_rollout_check=False),
        dataclasses.replace(cc, action_gate=0.0, trajectory_gate=0.0),
    ):
        same, rep = pipeline.check_overrides_on_rollouts(cfg, run.model, run.params, off, "clean")
        assert same == off and rep == {"checked": False}
    with open(os.path.join(run_dir, "metrics.json")) as f:
        assert set(json.load(f)["override_check"]) == {"clean"}


@pytest.mark.slow
def test_two_processes_write_the_one_process_figures(run_dir, tmp_path):
    """The main job over two CPU processes on localhost (jax.distributed, gloo), resumed
    from the one-process run's checkpoint (both processes restore it; sharded training
    itself: tests/train/test_train_sharding.py): the calibration and evaluation rollouts
    use both processes' devices, process 0 alone writes the folder and prints, and the
    figures equal the one-process run's."""
    import shutil
    import socket
    import subprocess
    import sys

    from subprocess_env import ROOT

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = str(tmp_path / "two")
    os.makedirs(out)
    shutil.copy(os.path.join(run_dir, "manifest.json"), out)
    shutil.copytree(os.path.join(run_dir, "checkpoints"), os.path.join(out, "checkpoints"))
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": ROOT,
        "RECAPA_COORDINATOR": f"127.0.0.1:{port}",
        "RECAPA_NUM_PROCESSES": "2",
    }
    argv = ["--preset", "tiny", "--out", out, "--quiet", "--resamples", "100"]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "experiments.train_mjx", *argv],
            cwd=ROOT,
            env={**env, "RECAPA_PROCESS_ID": str(i)},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=1800) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
    assert f"results in {out}/" in outs[0][0] and "from checkpoint step 12" in outs[0][0]
    assert "[1/4]" not in outs[1][0] and "results in" not in outs[1][0]  # process 1: silent
    assert set(EXPECTED) <= set(os.listdir(out)) <= set(os.listdir(run_dir))
    assert len(os.listdir(os.path.join(out, "tb"))) == 1  # process 0's events only
    with open(os.path.join(out, "metrics.json")) as f:
        two = json.load(f)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        one = json.load(f)
    for key in ("success", "metrics", "paired_vs_off", "ledger", "comparison_off_to_on"):
        assert two[key] == one[key], key
    assert two["calibration"]["main"]["steps"] == one["calibration"]["main"]["steps"]
    for k, v in one["offline"]["main"].items():
        assert two["offline"]["main"][k] == pytest.approx(v, abs=1e-6), k
    with open(os.path.join(out, "config.json")) as f:
        assert len(json.load(f)["devices"]) == 2
