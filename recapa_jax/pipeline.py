"""What a run is: demonstrations -> held-out split -> training -> offline accuracies ->
evaluation rollouts with the correction on, off (and per tier) on the same tasks ->
summaries, metrics, results folder (:func:`run_main_job`; over seeds :func:`run_seeds`).
The ablation sweep (:mod:`recapa_jax.sweep`) composes the same pieces; the suite
(:mod:`recapa_jax.suites`) supplies what is benchmark-specific."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import types
from collections.abc import Callable
from dataclasses import dataclass

import jax
import numpy as np
from jax.experimental import multihost_utils

from recapa_jax import episodes as episodes_lib
from recapa_jax import files, suites
from recapa_jax import metrics as M
from recapa_jax.calibration import (
    calibrate,
    fit_action_on_rollouts,
    fit_overrides_on_rollouts,
    fit_switch_on_rollouts,
)
from recapa_jax.config import ExperimentConfig
from recapa_jax.data import demos as demos_lib
from recapa_jax.envs.tasks import episode_family
from recapa_jax.errors import UsageError
from recapa_jax.inference.correction import HIRO_FROM_DATA, CorrectionConfig
from recapa_jax.metrics.estimators.bootstrap import paired_difference_ci, rate_ci
from recapa_jax.models.recapa import Recapa
from recapa_jax.reporting import plots
from recapa_jax.reporting.seeds import run_arrays, seeds_report
from recapa_jax.reporting.tables import fmt, main_job_markdown
from recapa_jax.summaries import override_ledger, step_table
from recapa_jax.train.forward import fit_forward_head
from recapa_jax.train.loop import TrainResult, load_checkpoint, resolve_epochs, train
from recapa_jax.train.offline import offline_accuracies
from recapa_jax.train.sharding import barrier, make_mesh, process_rows, to_host

TIERS = ("action", "subgoal", "trajectory")
LEVELS = ("action", "subgoal")


def held_out_split(episodes, data_cfg):
    """The last ``data_cfg.num_held_out`` demonstrations are held out for the offline
    accuracies. -> (train episodes, held-out episodes)."""
    n = data_cfg.num_held_out
    return jax.tree.map(lambda x: x[:-n], episodes), jax.tree.map(lambda x: x[-n:], episodes)


def validation_split(episodes, train_cfg):
    """Training demonstrations -> (fit episodes, validation episodes or None when
    ``val_fraction`` is 0): a ``train_cfg.seed`` permutation picks ``round(val_fraction *
    E)`` (>= 1) episodes for stage 2 to validate on; both keep the demonstrations' order."""
    if not train_cfg.val_fraction:
        return episodes, None
    n = int(np.asarray(episodes.lengths).shape[0])
    n_val = max(1, round(train_cfg.val_fraction * n))
    if n_val >= n:
        raise UsageError(
            f"train.val_fraction={train_cfg.val_fraction} of {n} demonstrations "
            "leaves none to train on"
        )
    perm = np.random.default_rng(train_cfg.seed).permutation(n)
    take = lambda rows: jax.tree.map(lambda x: np.asarray(x)[np.sort(rows)], episodes)
    return take(perm[n_val:]), take(perm[:n_val])


def validation_fn(model, val_episodes, max_anchors: int = 2048):
    """train()'s ``val_fn``: ``params -> bc_acc`` on ``val_episodes`` (fixed anchors)."""
    val = jax.tree.map(jax.numpy.asarray, val_episodes)

    def val_fn(params) -> float:
        if jax.process_count() > 1:  # sharded over every process: this process's own copy
            params = to_host(params)
        return float(offline_accuracies(params, model, val, max_anchors=max_anchors)["bc_acc"])

    return val_fn


def resolve_correction(cc: CorrectionConfig, train_episodes) -> CorrectionConfig:
    """A correction with its data-derived values filled in: HIRO's open-loop subgoal
    interval (-1) becomes the mean expert steps per subgoal."""
    if cc.fixed_subgoal_interval != HIRO_FROM_DATA:
        return cc
    steps = np.asarray(train_episodes.lengths).sum()
    interval = int(round(steps / max(np.asarray(train_episodes.num_subgoals).sum(), 1)))
    return dataclasses.replace(cc, fixed_subgoal_interval=max(1, interval))


def evaluation_runs(cfg: ExperimentConfig, cc: CorrectionConfig | None = None):
    """``correction_on`` (the configured correction), ``correction_off`` (the plain
    policy) and, with ``eval.per_tier``, ``only_<tier>_tier`` for each tier alone.
    -> {run name: CorrectionConfig}."""
    cc = cfg.correction if cc is None else cc
    per_tier = {f"only_{t}_tier": cc.tiers(t) for t in (TIERS if cfg.eval.per_tier else ())}
    return {"correction_on": cc, "correction_off": cc.off(), **per_tier}


def fit_correction(cfg: ExperimentConfig, model, params, calibration_episodes, policy_states=None):
    """The run's correction with its numbers fitted on the calibration split
    (:func:`recapa_jax.calibration.calibrate`; a forward-scored action tier on
    ``policy_states``), or as configured when not calibrated. -> (cc, report)."""
    cc = cfg.correction
    if not cc.calibrate or not cc.any_tier or calibration_episodes is None:
        return cc, {"calibrated": False}
    states = policy_states if cc.action_score == "forward" else None
    fitted, report = calibrate(params, model, calibration_episodes, cc, action_states=states)
    return fitted, {"calibrated": True, **report}


def _calibration_rollouts(cfg: ExperimentConfig, model, params, cc: CorrectionConfig, regime):
    """``cc``'s rollouts of the calibration tasks under ``regime`` (the checks' data)."""
    suite = suites.get(cfg.suite)
    tasks = suite.calibration_tasks(cfg)
    pert = suite.perturbation_of(cfg, regime)
    return evaluate(cfg, model, params, cc, tasks, local_mesh(len(tasks)), pert)


def _rollout_check(cfg, model, params, cc, regime, applies, rollout_cc, ledger_key, fit):
    """``fit`` (keep or not) on the ``ledger_key`` override ledger of ``rollout_cc``'s
    calibration rollouts under ``regime``; skipped (keep) unless the check ``applies`` (it
    is on), the correction is calibrated and the schedule is closed-loop. -> (keep, report)."""
    if not (applies and cc.calibrate and cfg.data.calibration and cc.fixed_subgoal_interval == 0):
        return True, {"checked": False}
    logs = _calibration_rollouts(cfg, model, params, rollout_cc, regime)
    ledger = override_ledger(logs).get(ledger_key, {})
    keep, report = fit(ledger, int(np.asarray(logs.valid).sum()), cc.calibration_target)
    return keep, {"checked": True, "regime": regime, "tasks": int(len(logs.success)), **report}


def check_switch_on_rollouts(cfg: ExperimentConfig, model, params, cc: CorrectionConfig, regime):
    """The fitted subgoal switch kept or turned off for ``regime`` by the subgoal tier's
    own calibration rollouts (:func:`recapa_jax.calibration.fit_switch_on_rollouts`);
    skipped (``cc`` as given) also when the tier is off or never switches. -> (cc, report)."""
    applies = cc.switch_rollout_check and cc.use_subgoal_tier and cc.switch_threshold != -math.inf
    sub, fit = cc.tiers("subgoal"), fit_switch_on_rollouts
    keep, report = _rollout_check(cfg, model, params, cc, regime, applies, sub, "subgoal", fit)
    return (cc if keep else dataclasses.replace(cc, switch_threshold=-math.inf)), report


def check_overrides_on_rollouts(cfg: ExperimentConfig, model, params, cc: CorrectionConfig, regime):
    """The override tiers kept, or turned off (gates 0), for ``regime`` by the calibration
    rollouts of ``cc`` as it is evaluated (:func:`recapa_jax.calibration.
    fit_overrides_on_rollouts`); skipped also when no tier can override. -> (cc, report)."""
    can = (cc.use_action_tier and cc.action_gate > 0) or (
        cc.use_trajectory_tier and cc.trajectory_gate > 0
    )
    applies, fit = cc.override_rollout_check and can, fit_overrides_on_rollouts
    tiers = dataclasses.replace(cc, use_cycle_tier=False)  # the cycle tier has no numbers
    keep, report = _rollout_check(cfg, model, params, cc, regime, applies, tiers, "all_tiers", fit)
    return (cc if keep else dataclasses.replace(cc, action_gate=0.0, trajectory_gate=0.0)), report


def refit_action_on_rollouts(cfg: ExperimentConfig, model, params, cc: CorrectionConfig, regime):
    """With ``correction.action_fit_on_rollouts``: the action tier refitted on the plain
    policy's calibration rollouts under ``regime``. -> (cc, report or None: skipped)."""
    if not (cc.calibrate and cc.action_fit_on_rollouts and cc.use_action_tier):
        return cc, None
    logs = _calibration_rollouts(cfg, model, params, cc.off(), regime)
    fitted, report = fit_action_on_rollouts(logs, cc, cc.calibration_target)
    return dataclasses.replace(cc, **fitted), {**fitted, **report}


def check_on_rollouts(cfg: ExperimentConfig, model, params, cc: CorrectionConfig, regime):
    """The subgoal switch checked, the action tier refitted, the override tiers checked,
    in that order. -> (cc, switch report, overrides report)."""
    cc, switch = check_switch_on_rollouts(cfg, model, params, cc, regime)
    cc, fit = refit_action_on_rollouts(cfg, model, params, cc, regime)
    cc, overrides = check_overrides_on_rollouts(cfg, model, params, cc, regime)
    return cc, switch, overrides if fit is None else {**overrides, "action_fit": fit}


def train_model(
    cfg: ExperimentConfig,
    train_episodes,
    workdir: str | None,
    echo: Callable[[str], None] = lambda s: None,
) -> TrainResult:
    """Stage 1 + stage 2 on ``train_episodes`` less :func:`validation_split`'s (stage 2
    then returns its best validated parameters), then :func:`on_policy_finetune` and
    :func:`fit_forward` when configured: the main job and the sweep get the same model
    for a config. A checkpoint under ``workdir`` is resumed. ``progress`` is stage 2's."""
    suite = suites.get(cfg.suite)
    fit_eps, val_eps = validation_split(train_episodes, cfg.train)
    val_fn = None if val_eps is None else validation_fn(Recapa(cfg.model), val_eps)
    result = train(cfg.training(), fit_eps, neg_fn=suite.neg_fn, workdir=workdir, val_fn=val_fn)
    if cfg.train.on_policy_rounds:
        result = on_policy_finetune(cfg, result, fit_eps, workdir, echo)
    if cfg.train.forward_tasks:
        params, result.forward, result.forward_states = fit_forward(
            cfg, result.model, result.params, echo, workdir
        )
        result.state = result.state.replace(params=params)
    if jax.process_count() > 1:  # sharded over every process: this process's own copy
        result.state = result.state.replace(params=to_host(result.params))
    return result


def local_mesh(num_tasks: int, echo: Callable[[str], None] | None = None):
    """A mesh over the local devices when the tasks split evenly over them, else None."""
    n_dev = jax.local_device_count()
    if n_dev > 1 and num_tasks % n_dev == 0:
        return make_mesh(jax.local_devices())
    if n_dev > 1 and echo is not None:
        echo(f"      note: {num_tasks} episodes do not split over {n_dev} devices; one is used")
    return None


def evaluate(
    cfg: ExperimentConfig,
    model,
    params,
    correction: CorrectionConfig,
    tasks=None,
    mesh=None,
    perturbation=None,
):
    """Roll the policy out on ``tasks`` (default: the run's evaluation tasks) under
    ``perturbation`` (default: the clean regime's) -> StepLogs (NumPy, [N, ...]). The
    runner is compiled once per (env, model, correction structure, mesh, N) and takes
    ``params``: checkpoints and seeds of one model share it."""
    suite = suites.get(cfg.suite)
    tasks = suite.eval_tasks(cfg) if tasks is None else tasks
    return suite.evaluator(cfg, model, correction, mesh)(params, tasks, perturbation)


def episode_metrics(logs, label: str, seed: int, resamples: int, at_injected: bool = False):
    """EPR / PAC (both levels, bootstrap CIs over episodes) of rollout logs; context: the
    step's subgoal, the task's horizon and family. ``at_injected``: the cases are the
    injected errors (in the slip regime: conditional on the slip), not the first ones."""
    lengths = np.asarray(logs.valid).sum(1)
    errors = {"action": np.asarray(logs.error_action), "subgoal": np.asarray(logs.error_subgoal)}
    cases = None
    if at_injected:
        inj = np.asarray(logs.injected)
        cases = {
            k: M.injected_case_times_from_arrays(e, inj, lengths)[0] for k, e in errors.items()
        }
    return M.metrics_from_arrays(
        errors,
        lengths,
        subgoal=np.asarray(logs.subgoal),
        horizon=np.asarray(logs.num_subgoals),
        category=episode_family(np.asarray(logs.family)),
        case_times=cases,
        options=M.MetricsOptions(n_resamples=resamples, seed=seed, warn=False),
        label=label,
    )


def slipped(logs) -> np.ndarray:
    """[N] bool: the episodes with an injected step (in the slip regime: those that
    slipped; an episode may end before its slip is due)."""
    return np.asarray(logs.injected).any(axis=1)


def _levels(res) -> dict:
    """{level: EPR/PAC dict} of a MetricsResult."""
    d = res.to_dict()
    return {lv: d[lv] for lv in LEVELS if lv in d}


def slip_report(logs, label: str, seed: int, resamples: int) -> dict:
    """The slip regime's figures conditional on the slip: how many episodes slipped,
    their success (recovery, bootstrap CI) and EPR / PAC with the slip as the case."""
    s, rng = slipped(logs), np.random.default_rng(seed)
    return {
        "slipped": int(s.sum()),
        "episodes": int(s.size),
        "recovery": rate_ci(np.asarray(logs.success)[s], rng, resamples),
        "metrics": _levels(episode_metrics(logs, label, seed, resamples, at_injected=True)),
    }


SUMMARY_KEYS = tuple(
    "overall by_horizon by_family by_template failure_taxonomy steps error_rate_action "
    "error_rate_subgoal decisions".split()
)


def summarise(cfg: ExperimentConfig, logs, label: str, metrics_seed: int):
    """One evaluation's success summary (the :data:`SUMMARY_KEYS` of the suite's, in its
    order) and EPR / PAC (:func:`episode_metrics`). -> (dict, MetricsResult); the main
    job and the sweep alike."""
    summ = suites.get(cfg.suite).summarize_success(logs, seed=cfg.seed)
    success = {k: v for k, v in summ.items() if k in SUMMARY_KEYS}
    return success, episode_metrics(logs, label, metrics_seed, cfg.eval.resamples)


def run_summary(cfg: ExperimentConfig, logs, label: str, metrics_seed: int) -> dict:
    """{"success": success summary, "metrics": {level: EPR/PAC dict}} of one evaluation."""
    success, res = summarise(cfg, logs, label, metrics_seed)
    return {"success": success, "metrics": _levels(res)}


@dataclass
class TrainedModel:
    """One trained model of a run and its fitted correction."""

    name: str
    result: TrainResult
    correction: CorrectionConfig
    calibration: dict
    offline: dict


@dataclass
class MainJobResult:
    """What :func:`run_main_job` computed (and wrote under ``out``); the success summaries
    and override ledgers are the payload's ``success`` and ``ledger``."""

    config: ExperimentConfig
    models: dict  # {"main" | "low_data": TrainedModel}
    corrections: dict  # {regime: CorrectionConfig evaluated}
    metrics: dict  # {regime: {run: MetricsResult}}
    logs: dict  # {regime: {run: StepLogs}}
    payload: dict  # metrics.json
    markdown: str  # results.md


def _log_name(regime: str, run: str) -> str:
    return run if regime == "clean" else f"{regime}__{run}"


# what the on-policy fine-tuning trains: the correction's scores, not the policy
ON_POLICY_FROZEN = ("text_encoder", "action_encoder", "action_head", "goal_readout")


def on_policy_finetune(cfg, result: TrainResult, train_eps, workdir, echo) -> TrainResult:
    """Beyond the paper: ``train.on_policy_rounds`` rounds of rolling the plain policy out
    on fresh training tasks and fine-tuning on those states, labelled by the oracle and
    mixed with the demonstrations. ``train.on_policy_target`` "scores": the correction's
    scores by the ranking terms and the subgoal alignment on this round's visits, the
    policy frozen (:data:`ON_POLICY_FROZEN`); "policy" (DAgger): the whole model by the
    stage-2 loss on every round's visits so far. The result keeps ``result.progress``
    (stage 2's; the fine-tuning validates nothing)."""
    suite = suites.get(cfg.suite)
    if not hasattr(suite, "on_policy_episodes"):
        raise UsageError(
            f"train.on_policy_rounds={cfg.train.on_policy_rounds}: the {cfg.suite} suite "
            "cannot roll the policy out for on-policy labels yet (set it to 0)"
        )
    tc, progress = cfg.train, getattr(result, "progress", None)  # any model + params will do
    ft, dagger = on_policy_config(cfg), tc.on_policy_target == "policy"
    data = episodes_lib.concatenate(train_eps)  # labels = actions: the visits carry theirs
    data = data.replace(labels=np.asarray(data.targets))
    for r in range(tc.on_policy_rounds):
        visited = suite.on_policy_episodes(
            cfg, result.model, result.params, cfg.correction.off(), tc.on_policy_episodes, r
        )
        if tc.on_policy_max_steps:  # the suite may have stopped its rollouts there already
            cut = np.arange(visited.max_steps) < tc.on_policy_max_steps
            valid = np.asarray(visited.valid) & cut
            visited = visited.replace(valid=valid, lengths=valid.sum(1).astype(np.int32))
        mixed = episodes_lib.concatenate(data, visited)
        data = mixed if dagger else data
        errors = float(np.asarray(visited.error_action)[np.asarray(visited.valid)].mean())
        echo(
            f"      on-policy round {r + 1}: {tc.on_policy_episodes} episodes of the policy "
            f"({int(np.asarray(visited.valid).sum())} steps, action error rate {errors:.3f}), "
            f"fine-tuning the {'whole model' if dagger else 'scores'} {tc.on_policy_steps} steps"
        )
        rt = ft.replace(train=dataclasses.replace(ft.train, seed=tc.seed + 1000 * (r + 1)))
        wd = None if workdir is None else os.path.join(workdir, f"on_policy_{r + 1}")
        result = train(
            rt,
            mixed,
            neg_fn=suite.neg_fn,
            workdir=wd,
            model=result.model,
            initial_params=result.params,
        )
    return dataclasses.replace(result, progress=progress)


def on_policy_config(cfg):
    """The training config of :func:`on_policy_finetune`'s rounds: ``on_policy_steps``
    of stage 2 with no validation; for the "scores" target the policy frozen and only
    the ranking terms and the alignment on, for "policy" the stage-2 loss as it is."""
    tc = cfg.train
    scores = tc.on_policy_target == "scores"
    train_cfg = dataclasses.replace(
        tc,
        stage1_steps=0,
        stage2_steps=tc.on_policy_steps,
        stage2_phases=(),
        stage2_epochs=0.0,
        val_fraction=0.0,  # nothing to validate the scores by; DAgger's gain is on its visits
        frozen=tuple(sorted(set(tc.frozen) | set(ON_POLICY_FROZEN))) if scores else tc.frozen,
        warmup_steps=min(tc.warmup_steps, tc.on_policy_steps // 5),
        on_policy_rounds=0,
    )
    loss = cfg.loss
    if scores:
        off = dict(use_bc=False, use_prediction=False, use_score=False, alignment="none")
        loss = dataclasses.replace(cfg.loss, **off)
    return cfg.training().replace(train=train_cfg, loss=loss)


def _num(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _branched_data(cfg, suite, model, params, path: str | None):
    """The suite's counterfactual data, kept in (and read back from) ``path``."""
    if path is not None and os.path.exists(path):
        data = {"scores": {}, "labels": {}}
        with np.load(path) as z:
            for key in z.files:
                part, name = key.split(".", 1)
                data[part][name] = z[key]
        for k in [k for k in data["labels"] if k.endswith("_matches_rollout")]:
            data["labels"][k] = float(data["labels"][k])
        return data["scores"], data["labels"]
    scores, labels = suite.counterfactual_data(
        cfg, model, params, cfg.correction, progress=cfg.train.progress
    )
    if path is not None and jax.process_index() == 0:
        flat = {f"scores.{k}": v for k, v in scores.items()}
        files.write_npz(path, flat | {f"labels.{k}": np.asarray(v) for k, v in labels.items()})
    return scores, labels


def fit_forward(cfg, model, params, echo=lambda s: None, workdir=None) -> tuple:
    """Beyond the paper: the forward head fitted (:func:`~recapa_jax.train.forward.
    fit_forward_head`) on executed counterfactuals of the plain policy's rollouts of
    ``train.forward_tasks`` fresh training tasks; the rest of the model is kept. The
    branched data is kept as ``workdir/forward_data.npz`` (a resumed run reads it back).
    -> (params, the fit's report, its held-out policy states scored by the fitted head)."""
    suite = suites.get(cfg.suite)
    if not hasattr(suite, "counterfactual_data"):
        raise UsageError(
            f"train.forward_tasks={cfg.train.forward_tasks}: the {cfg.suite} suite cannot "
            "branch candidate actions yet (set it to 0)"
        )
    t0 = time.time()
    path = None if workdir is None else os.path.join(workdir, "forward_data.npz")
    scores, labels = _branched_data(cfg, suite, model, params, path)
    params, report, states = fit_forward_head(
        params, model, scores, labels, cfg.train.forward_steps, seed=cfg.train.seed
    )
    report.update(
        tasks=cfg.train.forward_tasks,
        **{k: v for k, v in labels.items() if k.endswith("_matches_rollout")},  # wiring
        seconds=round(time.time() - t0, 1),
    )
    echo(
        f"      forward head: {report['states']} visited states x {report['candidates']} "
        f"candidates branched ({report['seconds']:.0f} s); held-out BCE "
        f"{_num(report['held_out_bce'])} (base rate {_num(report['held_out_bce_base_rate'])}); "
        f"AUROC of 'top-1 wrong': forward {_num(report['auroc_top1_wrong_forward'])}, "
        f"logit margin {_num(report['auroc_top1_wrong_logit_margin'])}"
    )
    return params, report, states


def _echo_trained(echo, name: str, offline: dict, progress, report: dict) -> None:
    """Echo one trained model's offline accuracies, validation and calibration."""
    echo(
        f"      {name}: held-out expert steps: "
        + ", ".join(f"{k}={v:.3f}" for k, v in offline.items())
    )
    if progress.best_step is not None:
        echo(
            f"      {name}: {progress.steps} steps, {progress.epochs:.2f} stage-2 epochs; "
            f"validation flattened at step {progress.flattened_at} (epoch "
            f"{progress.best_epoch:.2f}, {max(v for _, v in progress.val_curve):.3f})"
            + (", stopped by patience" if progress.stopped_by_patience else "")
        )
    if report.get("calibrated"):
        tiers = [t for t in ("action", "trajectory") if t in report]
        fixes = [f"{t} fixes {report[t]['fixes']} breaks {report[t]['breaks']}" for t in tiers]
        echo(
            f"      {name}: correction calibrated on {report['steps']} steps "
            f"(target {report['target']:.3f}): " + ", ".join(fixes)
        )


def prepare_model(cfg, name, train_eps, held_eps, cal_eps, workdir, echo) -> TrainedModel:
    """Train (or resume), measure the offline accuracies, fit the correction."""
    result = train_model(cfg, train_eps, workdir=workdir, echo=echo)
    offline = offline_accuracies(
        result.params, result.model, jax.tree.map(jax.numpy.asarray, held_eps), max_anchors=2048
    )
    offline = {k: float(v) for k, v in offline.items() if np.ndim(v) == 0}
    cc, report = fit_correction(cfg, result.model, result.params, cal_eps, result.forward_states)
    _echo_trained(echo, name, offline, result.progress, report)
    return TrainedModel(name, result, resolve_correction(cc, train_eps), report, offline)


def _demonstrations(cfg, suite, out: str, writer: bool, progress: bool, echo):
    """Stage 1: the demonstrations (``out/demos.npz``), the held-out split and the
    calibration split. -> (all, train, held-out, calibration or None)."""
    echo(f"[1/4] expert demonstrations: {cfg.data.demos} episodes")
    eps = suite.demonstrations(cfg, progress=progress)
    if writer:
        os.makedirs(out, exist_ok=True)
        suite.save_demonstrations(os.path.join(out, "demos.npz"), eps, cfg)
    train_eps, held_eps = held_out_split(eps, cfg.data)
    cal_eps = None
    if cfg.correction.calibrate and cfg.correction.any_tier and cfg.data.calibration:
        cal_eps = suite.calibration_demonstrations(cfg, progress=progress)
    echo(
        f"      oracle success {float(np.mean(eps.success)):.3f}, mean length "
        f"{float(np.mean(eps.lengths)):.1f} steps"
        + (f"; {cfg.data.calibration} calibration episodes" if cal_eps is not None else "")
    )
    return eps, train_eps, held_eps, cal_eps


def _train_models(cfg, train_eps, held_eps, cal_eps, out: str, echo) -> dict:
    """Stage 2: the main model and, with the ``low_data`` regime, the low-data one."""
    stage2 = cfg.train.stage2_epochs
    stage2 = f"{stage2:g} epochs" if stage2 else f"{cfg.train.stage2_total} steps"
    echo(f"[2/4] training: stage 1 {cfg.train.stage1_steps} steps + stage 2 {stage2}")
    models = {"main": prepare_model(cfg, "main", train_eps, held_eps, cal_eps, out, echo)}
    if "low_data" in cfg.eval.regimes:
        n_low = max(4, int(round(cfg.eval.low_data_fraction * train_eps.lengths.shape[0])))
        low_eps = jax.tree.map(lambda x: x[:n_low], train_eps)
        echo(f"      low_data: {n_low} training demonstrations")
        models["low_data"] = prepare_model(
            cfg, "low_data", low_eps, held_eps, cal_eps, os.path.join(out, "low_data"), echo
        )
    return models


def _check_on_rollouts(cfg, model_of: dict, echo):
    """:func:`check_on_rollouts` per regime. -> {regime: x} of the correction, the
    switch report and the overrides report."""
    corrections, checks, override_checks = {}, {}, {}
    for regime, tm in model_of.items():
        r = tm.result
        cc, chk, ochk = check_on_rollouts(cfg, r.model, r.params, tm.correction, regime)
        corrections[regime], checks[regime], override_checks[regime] = cc, chk, ochk
        if chk["checked"]:
            echo(
                f"      {regime}: subgoal switch on {chk['tasks']} calibration rollouts: "
                f"{chk['switches']} switches, {chk['caught_up']} caught up, "
                f"{chk['premature']} premature -> {'kept' if chk['kept'] else 'off'}"
            )
        if "action_fit" in ochk:
            fit = ochk["action_fit"]
            echo(
                f"      {regime}: action tier refitted on {fit['steps']} steps of the plain "
                f"policy's calibration rollouts: {fit['fixes']} fixes, {fit['breaks']} breaks"
                + (" -> never overrides" if fit.get("action_gate") == 0.0 else "")
            )
        if ochk["checked"]:
            echo(
                f"      {regime}: override tiers on {ochk['tasks']} calibration rollouts: "
                f"{ochk['overrides']} overrides, {ochk['fixes']} fixes, {ochk['breaks']} "
                f"breaks -> {'kept' if ochk['kept'] else 'off'}"
            )
    return corrections, checks, override_checks


def _evaluate_regimes(cfg, suite, model_of: dict, corrections: dict, echo):
    """Stage 3: every regime x run on this process's block of the evaluation tasks.
    -> {regime: {run: x}} of the logs, success summaries, MetricsResults, ledgers."""
    tasks = suite.eval_tasks(cfg)[process_rows(cfg.eval.episodes)]
    mesh = local_mesh(len(tasks), echo)
    echo(
        f"[3/4] evaluation: {cfg.eval.episodes} held-out tasks x {len(evaluation_runs(cfg))} "
        f"runs x {len(cfg.eval.regimes)} regimes ({', '.join(cfg.eval.regimes)})"
    )
    logs, summaries, metric_results, ledgers = ({r: {} for r in model_of} for _ in range(4))
    for regime, tm in model_of.items():
        pert = suite.perturbation_of(cfg, regime)  # low_data: the clean perturbation
        for i, (name, cc) in enumerate(evaluation_runs(cfg, corrections[regime]).items()):
            t0 = time.time()
            lg = logs[regime][name] = _gathered(
                evaluate(cfg, tm.result.model, tm.result.params, cc, tasks, mesh, pert)
            )
            summ, metric_results[regime][name] = summarise(cfg, lg, name, cfg.seed + i)
            summaries[regime][name], ledgers[regime][name] = summ, override_ledger(lg)
            after = ""
            if regime == "slip":
                slip = summ["slip"] = slip_report(lg, name, cfg.seed + i, cfg.eval.resamples)
                after = f", {slip['slipped']} slipped, recovery {fmt(slip['recovery'])}"
            sr, secs = summ["overall"]["value"], time.time() - t0
            echo(f"      {regime:>9} {name}: success {sr:.3f}{after} ({secs:.0f} s)")
    return logs, summaries, metric_results, ledgers


def _paired_vs_off(cfg, logs_by_run: dict, regime: str) -> dict:
    """{run: its paired success difference to ``correction_off``} of one regime; in the
    slip regime also ``recovery``, the difference on the tasks that slipped in both."""
    off, out, n = logs_by_run["correction_off"], {}, cfg.eval.resamples
    for name, lg in logs_by_run.items():
        if name == "correction_off":
            continue
        a, b = np.asarray(off.success), np.asarray(lg.success)
        out[name] = paired_difference_ci(a, b, n, cfg.seed)
        if regime == "slip":
            both = slipped(off) & slipped(lg)
            out[name]["recovery"] = paired_difference_ci(a[both], b[both], n, cfg.seed)
    return out


def _pac_by_task_length(cfg, logs_by_run: dict) -> dict:
    """{run: {horizon: {level: PAC slope dict}}} of the clean regime's runs."""
    grouped = {}
    for name, lg in logs_by_run.items():
        g = M.group_metrics(
            step_table(lg), by="horizon", n_resamples=200, seed=cfg.seed, warn=False
        ).to_dict()
        grouped[name] = {
            str(h): {lv: g["groups"][h][lv]["pac_slope"] for lv in LEVELS} for h in g["groups"]
        }
    return grouped


def _evaluation_payload(cfg, logs, summaries, metrics, ledgers) -> dict:
    """``metrics.json``'s evaluation part: per regime and run the success summaries,
    EPR / PAC, the paired difference to ``correction_off``, the ledgers, the comparison
    off -> on; PAC by task length of the first regime's runs."""
    return {
        "regimes": list(cfg.eval.regimes),
        "success": summaries,
        "metrics": {r: {k: v.to_dict() for k, v in by.items()} for r, by in metrics.items()},
        "paired_vs_off": {r: _paired_vs_off(cfg, by_run, r) for r, by_run in logs.items()},
        "ledger": ledgers,
        "comparison_off_to_on": {
            r: M.compare(by["correction_off"], by["correction_on"]).to_dict()
            for r, by in metrics.items()
        },
        "pac_by_task_length": _pac_by_task_length(cfg, logs[cfg.eval.regimes[0]]),
    }


def run_main_job(
    cfg: ExperimentConfig, out: str, progress: bool = True, echo: Callable[[str], None] = print
) -> MainJobResult:
    """The main job on a resolved config, writing its results folder ``out``:
    ``config.json`` (with the calibrated correction), ``demos.npz``, ``checkpoints/`` and
    ``tb/`` (``low_data/`` for the low-data model), ``logs_<run>.npz`` and
    ``steps_<run>.jsonl`` (for ``python -m recapa_jax.metrics``) per evaluation
    (``<regime>__<run>`` beyond clean), ``metrics.json``, ``results.md`` and the plots.

    With several processes (``jax.distributed``) training is sharded over every
    process's devices, each process rolls out its block of the evaluation tasks (the logs
    are gathered), and process 0 alone echoes and writes ``out``."""
    t_start = time.time()
    writer = jax.process_index() == 0
    echo = echo if writer else (lambda s: None)
    barrier("recapa_main_job")  # process 0 has claimed the folder
    suite = suites.get(cfg.suite)
    eps, train_eps, held_eps, cal_eps = _demonstrations(cfg, suite, out, writer, progress, echo)
    models = _train_models(cfg, train_eps, held_eps, cal_eps, out, echo)
    model_of = {r: models["low_data" if r == "low_data" else "main"] for r in cfg.eval.regimes}
    corrections, switch_checks, override_checks = _check_on_rollouts(cfg, model_of, echo)
    logs, summaries, metrics, ledgers = _evaluate_regimes(cfg, suite, model_of, corrections, echo)
    echo("[4/4] writing results")
    wall = time.time() - t_start
    payload = _evaluation_payload(cfg, logs, summaries, metrics, ledgers)
    per_model = lambda f: {name: f(m) for name, m in models.items()}
    payload.update(
        offline=per_model(lambda m: m.offline),
        forward=per_model(lambda m: m.result.forward),
        calibration=per_model(lambda m: m.calibration),
        switch_check=switch_checks,
        override_check=override_checks,
        oracle_demo_success=float(np.mean(eps.success)),
        wall_seconds=wall,
        train_trace_counts=per_model(lambda m: m.result.trace_counts),
        training=per_model(lambda m: m.result.progress.to_dict()),
    )
    text = main_job_markdown(payload, suite.title(cfg))
    result = MainJobResult(cfg, models, corrections, metrics, logs, payload, text)
    if writer:
        write_main_job(out, result)
    return result


def _gathered(logs):
    """This process's block of rollout logs -> every process's, concatenated along N."""
    if jax.process_count() == 1:
        return logs
    barrier("recapa_gather_logs")  # the processes may finish their blocks far apart
    return jax.tree.map(
        lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), logs
    )


def write_main_job(out: str, result: MainJobResult) -> None:
    """The main job's files (see :func:`run_main_job`) from its results."""
    asdict, path = dataclasses.asdict, lambda name: os.path.join(out, name)
    config_doc = {
        **result.config.to_dict(),
        "devices": [str(d) for d in jax.devices()],
        "calibrated_correction": {n: asdict(m.correction) for n, m in result.models.items()},
        "correction_by_regime": {r: asdict(c) for r, c in result.corrections.items()},
    }
    files.write_json(path("config.json"), config_doc)
    for regime, by_run in result.logs.items():
        for name, lg in by_run.items():
            stem = _log_name(regime, name)
            files.write_npz(path(f"logs_{stem}.npz"), files.flatten_logs(lg))
            files.write_jsonl(path(f"steps_{stem}.jsonl"), step_table(lg))
    files.write_json(path("metrics.json"), result.payload)
    clean, summaries = result.config.eval.regimes[0], result.payload["success"]
    plots.plot_success_vs_horizon(summaries[clean], path("success_vs_horizon.png"))
    mets = result.metrics[clean]
    M.plot_curves(list(mets.values()), path("epr_pac_vs_k.png"), labels=list(mets))
    plots.plot_pac_vs_length(result.payload["pac_by_task_length"], path("pac_vs_length.png"))
    plots.plot_success_by_regime(summaries, path("success_by_regime.png"))
    on = result.logs[clean]["correction_on"]
    ep = int(np.argmax(np.asarray(on.error_action).any(-1)))  # the first with an error, or 0
    plots.plot_correction_trace(on, ep, path("correction_trace.png"))
    files.write_text(path("results.md"), result.markdown)


@dataclass
class LoadedRun:
    """A finished results folder: its config, demonstrations and trained parameters."""

    config: ExperimentConfig
    params: dict
    model: object
    train_episodes: object
    held_out_episodes: object


def load_run(out: str) -> LoadedRun:
    """Read a main-job results folder (``config.json``, ``demos.npz``, the latest
    checkpoint) without training. Raises FileNotFoundError or CheckpointError."""
    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: run python -m experiments.train_mjx first")
    with open(path) as f:
        cfg = ExperimentConfig.from_dict(json.load(f))  # devices, corrections: not fields
    eps, _ = demos_lib.load_demos(os.path.join(out, "demos.npz"))
    train_eps, held = held_out_split(eps, cfg.data)
    return LoadedRun(cfg, trained_params(cfg, train_eps, out), Recapa(cfg.model), train_eps, held)


def trained_params(cfg: ExperimentConfig, train_episodes, workdir: str):
    """:func:`train_model`'s stage-2 parameters (best validated, if it validated) from
    ``workdir``'s checkpoints."""
    fit_eps, _ = validation_split(train_episodes, cfg.train)
    tc = resolve_epochs(cfg.training(), fit_eps)
    return load_checkpoint(tc, workdir, best=bool(cfg.train.val_fraction)).params


def run_seeds(
    configs: dict[int, ExperimentConfig],
    out: str,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> tuple[dict, str]:
    """The main job once per seed (``out/seed<s>/``), then the aggregate over seeds and
    tasks (:func:`~recapa_jax.reporting.seeds.seeds_report`: ``out/results.md``,
    ``summary.json``, ``success_by_regime.png``). A seed whose folder holds
    ``metrics.json`` is not rerun (its arrays and ledgers are read back).
    -> (the summary, its markdown)."""
    arrays, ledgers = {}, {}
    for seed, cfg in configs.items():
        folder, res = os.path.join(out, f"seed{seed}"), None
        arrays_file = os.path.join(folder, "arrays.npz")
        done = os.path.exists(os.path.join(folder, "metrics.json"))
        if done and os.path.exists(arrays_file):
            echo(f"== seed {seed}: finished in {folder}/, not rerun")
            with np.load(arrays_file) as z:
                flat = dict(z)
        elif done and (flat := _rebuild_arrays(folder)) is not None:
            echo(f"== seed {seed}: finished in {folder}/, arrays rebuilt from its logs, not rerun")
        else:
            echo(f"== seed {seed} -> {folder}/")
            res = run_main_job(cfg, folder, progress=progress, echo=echo)
            files.write_npz(arrays_file, flat := _seed_arrays(res.logs))
        for key, value in flat.items():
            regime, name, field = key.split("/")
            arrays.setdefault(regime, {}).setdefault(name, {}).setdefault(seed, {})[field] = value
        for regime, by_run in (res.payload["ledger"] if res else _saved_ledgers(folder)).items():
            for name, led in by_run.items():
                ledgers.setdefault(regime, {}).setdefault(name, {})[seed] = led
    summary, text = seeds_report(arrays, ledgers, list(configs), next(iter(configs.values())))
    files.write_json(os.path.join(out, "summary.json"), summary)
    files.write_text(os.path.join(out, "results.md"), text)
    regimes = summary["regimes"]
    overall = {
        r: {n: {"overall": c["success_rate"]} for n, c in by.items()} for r, by in regimes.items()
    }
    plots.plot_success_by_regime(overall, os.path.join(out, "success_by_regime.png"))
    return summary, text


def _seed_arrays(logs: dict) -> dict:
    """{regime: {run: StepLogs}} -> ``arrays.npz``'s {"<regime>/<run>/<field>": array}
    (:func:`~recapa_jax.reporting.seeds.run_arrays`)."""
    return {
        f"{regime}/{name}/{k}": v
        for regime, by_run in logs.items()
        for name, lg in by_run.items()
        for k, v in run_arrays(lg).items()
    }


def _saved_ledgers(folder: str) -> dict:
    """The override ledgers of a finished seed folder's ``metrics.json``."""
    with open(os.path.join(folder, "metrics.json")) as f:
        return json.load(f)["ledger"]


def _rebuild_arrays(folder: str) -> dict | None:
    """A finished seed folder's ``arrays.npz`` (missing: killed before writing it, or
    older) rebuilt from the ``logs_<run>.npz`` its ``metrics.json`` lists. -> its arrays,
    or None (nothing written) when any of those logs is missing."""
    runs = [(r, n) for r, by in _saved_ledgers(folder).items() for n in by]
    paths = {(r, n): os.path.join(folder, f"logs_{_log_name(r, n)}.npz") for r, n in runs}
    if not paths or not all(os.path.exists(p) for p in paths.values()):
        return None
    logs = {}
    for (regime, name), path in paths.items():
        with np.load(path) as z:
            logs.setdefault(regime, {})[name] = types.SimpleNamespace(**z)
    flat = _seed_arrays(logs)
    files.write_npz(os.path.join(folder, "arrays.npz"), flat)
    return flat
