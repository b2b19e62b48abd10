"""What a run is: demonstrations -> held-out split -> stage 1 + stage 2 training ->
offline accuracies -> evaluation rollouts with the correction on, off (and per tier) on
the same tasks -> summaries, metrics, results folder.

Entry points (``experiments/``) only parse arguments and call these functions; the
suite (:mod:`recapa_jax.suites`) supplies what is benchmark-specific. The pieces:

- :func:`held_out_split`          the last tenth of the demonstrations is held out
- :func:`resolve_correction`      fill a correction's data-derived values (HIRO interval)
- :func:`evaluation_runs`         the named corrections a run evaluates
- :func:`train_model`             stage 1 + stage 2 (resumes from ``workdir``)
- :func:`evaluate`                one compiled runner per model shape and correction,
                                  with the parameters as an argument
- :func:`episode_metrics`         EPR / PAC from the padded rollout arrays
- :func:`run_summary`             success summary and metrics of one evaluation
- :func:`run_main_job`            the main job, writing its results folder
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import jax
import numpy as np

from recapa_jax import suites
from recapa_jax import variants as variants_lib
from recapa_jax.config import ExperimentConfig
from recapa_jax.inference.correction import CorrectionConfig
from recapa_jax.train.loop import TrainResult, train
from recapa_jax.train.offline import offline_accuracies

TIERS = ("action", "subgoal", "trajectory")


def held_out_split(episodes, data_cfg):
    """The last ``data_cfg.num_held_out`` demonstrations are held out for the offline
    accuracies. -> (train episodes, held-out episodes)."""
    n_hold = data_cfg.num_held_out
    return (
        jax.tree.map(lambda x: x[:-n_hold], episodes),
        jax.tree.map(lambda x: x[-n_hold:], episodes),
    )


def hiro_interval(train_episodes) -> int:
    """HIRO's open-loop subgoal interval: the mean expert steps per subgoal."""
    lengths = np.asarray(train_episodes.lengths)
    subgoals = np.asarray(train_episodes.num_subgoals)
    return max(1, int(round(lengths.sum() / max(subgoals.sum(), 1))))


def resolve_correction(cc: CorrectionConfig, train_episodes) -> CorrectionConfig:
    """A correction with its data-derived values filled in (HIRO's interval, -1)."""
    if cc.fixed_subgoal_interval == variants_lib.HIRO_FROM_DATA:
        return dataclasses.replace(cc, fixed_subgoal_interval=hiro_interval(train_episodes))
    return cc


def evaluation_runs(cfg: ExperimentConfig) -> dict[str, CorrectionConfig]:
    """``correction_on`` (the configured correction), ``correction_off`` (the plain
    policy) and, with ``eval.per_tier``, ``only_<tier>_tier`` for each tier alone."""
    cc = cfg.correction
    runs = {"correction_on": cc, "correction_off": cc.off()}
    if cfg.eval.per_tier:
        for tier in TIERS:
            runs[f"only_{tier}_tier"] = dataclasses.replace(cc.off(), **{f"use_{tier}_tier": True})
    return runs


def train_model(cfg: ExperimentConfig, train_episodes, workdir: str | None) -> TrainResult:
    """Stage 1 + stage 2 on ``train_episodes`` with the suite's hard negatives; an
    existing checkpoint under ``workdir`` is resumed (after checking its config)."""
    suite = suites.get(cfg.suite)
    return train(cfg.training(), train_episodes, neg_fn=suite.neg_fn, workdir=workdir)


def local_mesh(num_tasks: int, echo: Callable[[str], None] | None = None):
    """A mesh over the local devices when the tasks split evenly over them, else None."""
    from recapa_jax.train.sharding import make_mesh

    n_dev = jax.local_device_count()
    if n_dev > 1 and num_tasks % n_dev == 0:
        return make_mesh(jax.local_devices())
    if n_dev > 1 and echo is not None:
        echo(f"      note: {num_tasks} episodes do not split over {n_dev} devices; one is used")
    return None


def evaluate(
    cfg: ExperimentConfig, model, params, correction: CorrectionConfig, tasks=None, mesh=None
):
    """Roll the policy out on the run's evaluation tasks -> StepLogs (NumPy, [N, ...]).

    The compiled runner is cached per (env, model, correction, injection, mesh) and takes
    ``params`` as an argument: evaluating N checkpoints or seeds of one model compiles once.
    """
    suite = suites.get(cfg.suite)
    tasks = suite.eval_tasks(cfg) if tasks is None else tasks
    return suite.evaluator(cfg, model, correction, mesh)(params, tasks)


def episode_metrics(logs, label: str, seed: int, resamples: int):
    """EPR / PAC (both levels, bootstrap CIs) of a run's rollout logs."""
    from recapa_jax import metrics as M
    from recapa_jax.summaries import step_table

    return M.metrics_from_steps(
        step_table(logs), label=label, n_resamples=resamples, seed=seed, warn=False
    )


SUMMARY_KEYS = (
    "overall",
    "by_horizon",
    "by_family",
    "by_template",
    "failure_taxonomy",
    "steps",
    "error_rate_action",
    "error_rate_subgoal",
    "decisions",
)


def run_summary(cfg: ExperimentConfig, logs, label: str, metrics_seed: int) -> dict:
    """{"success": success summary, "metrics": {level: EPR/PAC dict}} of one evaluation."""
    suite = suites.get(cfg.suite)
    summ = suite.summarize_success(logs, seed=cfg.seed)
    res = episode_metrics(logs, label, metrics_seed, cfg.eval.resamples)
    md = res.to_dict()
    return {
        "success": {k: summ[k] for k in SUMMARY_KEYS if k in summ},
        "metrics": {lv: md[lv] for lv in ("action", "subgoal") if lv in md},
    }


@dataclass
class MainJobResult:
    """What :func:`run_main_job` computed (and wrote under ``out``)."""

    config: ExperimentConfig
    offline: dict
    summaries: dict  # {run: success summary}
    metrics: dict  # {run: MetricsResult}
    logs: dict  # {run: StepLogs}
    payload: dict  # metrics.json
    markdown: str  # results.md
    wall_seconds: float


def run_main_job(
    cfg: ExperimentConfig,
    out: str,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> MainJobResult:
    """The main job on a resolved config, writing its results folder ``out``.

    Outputs: ``config.json``, ``demos.npz``, ``checkpoints/`` and ``tb/`` (training),
    ``logs_<run>.npz`` (rollout logs), ``steps_<run>.jsonl`` (per-step error log, readable
    by ``python -m recapa_jax.metrics``), ``metrics.json``, ``results.md`` and plots
    (``success_vs_horizon.png``, ``epr_pac_vs_k.png``, ``pac_vs_length.png``,
    ``correction_trace.png``).
    """
    from recapa_jax import metrics as M
    from recapa_jax.reporting import files, plots
    from recapa_jax.reporting.tables import main_job_markdown
    from recapa_jax.summaries import step_table

    t_start = time.time()
    suite = suites.get(cfg.suite)
    os.makedirs(out, exist_ok=True)
    files.write_json(
        os.path.join(out, "config.json"),
        {**cfg.to_dict(), "devices": [str(d) for d in jax.devices()]},
    )
    # 1. demonstrations (held-out tenth for the offline accuracies)
    echo(f"[1/4] expert demonstrations: {cfg.data.demos} episodes")
    eps = suite.demonstrations(cfg, progress=progress)
    suite.save_demonstrations(os.path.join(out, "demos.npz"), eps, cfg)
    train_eps, held_eps = held_out_split(eps, cfg.data)
    echo(
        f"      oracle success {float(np.mean(eps.success)):.3f}, mean length "
        f"{float(np.mean(eps.lengths)):.1f} steps"
    )
    # 2. training (stage 1 + stage 2)
    echo(
        f"[2/4] training: stage 1 {cfg.train.stage1_steps} + stage 2 {cfg.train.stage2_total} steps"
    )
    result = train_model(cfg, train_eps, workdir=out)
    params, model = result.params, result.model
    offline = offline_accuracies(
        params, model, jax.tree.map(jax.numpy.asarray, held_eps), max_anchors=2048
    )
    offline = {k: float(v) for k, v in offline.items() if np.ndim(v) == 0}
    echo("      held-out expert steps: " + ", ".join(f"{k}={v:.3f}" for k, v in offline.items()))
    # 3. evaluation rollouts, correction on and off, same tasks and seeds
    runs = evaluation_runs(cfg)
    echo(f"[3/4] evaluation: {cfg.eval.episodes} held-out tasks x {len(runs)} runs")
    tasks = suite.eval_tasks(cfg)
    mesh = local_mesh(cfg.eval.episodes, echo)
    logs, summaries, metric_results = {}, {}, {}
    for i, (name, cc) in enumerate(runs.items()):
        t0 = time.time()
        cc = resolve_correction(cc, train_eps)
        lg = evaluate(cfg, model, params, cc, tasks, mesh)
        logs[name] = lg
        files.write_npz(os.path.join(out, f"logs_{name}.npz"), files.flatten_logs(lg))
        files.write_jsonl(os.path.join(out, f"steps_{name}.jsonl"), step_table(lg))
        summaries[name] = suite.summarize_success(lg, seed=cfg.seed)
        metric_results[name] = episode_metrics(lg, name, cfg.seed + i, cfg.eval.resamples)
        echo(
            f"      {name}: success {summaries[name]['overall']['value']:.3f} "
            f"({time.time() - t0:.0f} s)"
        )
    # 4. reports
    echo("[4/4] writing results")
    metric_dicts = {k: v.to_dict() for k, v in metric_results.items()}
    comparison = M.compare(metric_results["correction_off"], metric_results["correction_on"])
    grouped = {}
    for name in runs:
        g = M.group_metrics(
            step_table(logs[name]), by="horizon", n_resamples=200, seed=cfg.seed, warn=False
        )
        gd = g.to_dict()
        grouped[name] = {
            str(h): {lv: gd["groups"][h][lv]["pac_slope"] for lv in ("action", "subgoal")}
            for h in gd["groups"]
        }
    wall = time.time() - t_start
    payload = {
        "success": summaries,
        "metrics": metric_dicts,
        "comparison_off_to_on": comparison.to_dict(),
        "pac_by_task_length": grouped,
        "offline": offline,
        "oracle_demo_success": float(np.mean(eps.success)),
        "wall_seconds": wall,
        "train_trace_counts": result.trace_counts,
    }
    files.write_json(os.path.join(out, "metrics.json"), payload)
    plots.plot_success_vs_horizon(summaries, os.path.join(out, "success_vs_horizon.png"))
    M.plot_curves(
        [metric_results[r] for r in runs], os.path.join(out, "epr_pac_vs_k.png"), labels=list(runs)
    )
    plots.plot_pac_vs_length(grouped, os.path.join(out, "pac_vs_length.png"))
    on = logs["correction_on"]
    ea = np.asarray(on.error_action)
    ep = int(np.argmax(ea.sum(-1) > 0)) if ea.any() else 0
    plots.plot_correction_trace(on, ep, os.path.join(out, "correction_trace.png"))
    text = main_job_markdown(summaries, metric_dicts, offline, wall)
    files.write_text(os.path.join(out, "results.md"), text)
    return MainJobResult(
        config=cfg,
        offline=offline,
        summaries=summaries,
        metrics=metric_results,
        logs=logs,
        payload=payload,
        markdown=text,
        wall_seconds=wall,
    )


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
    import json

    from recapa_jax.data import demos as demos_lib
    from recapa_jax.models.recapa import Recapa
    from recapa_jax.train.loop import load_checkpoint

    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: run python -m experiments.train_mjx first")
    with open(path) as f:
        saved = json.load(f)
    saved.pop("devices", None)
    cfg = ExperimentConfig.from_dict(saved)
    eps, _ = demos_lib.load_demos(os.path.join(out, "demos.npz"))
    train_eps, held = held_out_split(eps, cfg.data)
    state = load_checkpoint(cfg.training(), out)
    return LoadedRun(cfg, state.params, Recapa(cfg.model), train_eps, held)
