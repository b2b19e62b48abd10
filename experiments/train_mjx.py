"""The main job: demonstrations -> stage 1 -> stage 2 -> evaluation with and
without the three-tier correction -> results folder and summary table.

    python -m experiments.train_mjx                 # default CPU preset (minutes)
    python -m experiments.train_mjx --preset paper  # the paper's hyperparameters (GPU)
    python -m experiments.train_mjx --help

Outputs in ``--out`` (default ``results/train_mjx_<preset>``): ``config.json``,
``demos.npz``, ``checkpoints/`` and ``tb/`` (from training), ``logs_<run>.npz`` (the
rollout logs), ``steps_<run>.jsonl`` (per-step error log, readable by
``python -m recapa_jax.metrics``), ``metrics.json``, ``results.md`` and plots
(``success_vs_horizon.png``, ``epr_pac_vs_k.png``, ``pac_vs_length.png``,
``correction_trace.png``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

PRESETS = {
    # env: training tasks; eval uses the same horizons with every prompt template
    "default": dict(
        env=dict(min_horizon=1, max_horizon=3, num_objects=4),
        demos=1280,
        eval_episodes=64,
        demo_chunk=64,
        # on top of the library's default config: enough steps for 1,280 demos, the
        # subgoal-start steps (where most held-out errors were) drawn 4x as often, and a
        # subgoal window about one subgoal long (see README, "Main job")
        overrides=(
            "train.stage2_steps=1200",
            "train.boundary_weight=3",
            "model.subgoal_window=6",
        ),
    ),
    "paper": dict(
        env=dict(min_horizon=1, max_horizon=12, num_objects=6),
        demos=20_000,
        eval_episodes=4096,
        demo_chunk=2048,
    ),
    # the end-to-end test's configuration (seconds of compute after compilation)
    "tiny": dict(
        env=dict(min_horizon=1, max_horizon=2, num_objects=3),
        demos=16,
        eval_episodes=8,
        demo_chunk=16,
        overrides=(
            "train.stage1_steps=4",
            "train.stage2_steps=8",
            "train.batch_size=8",
            "train.log_every=4",
            "train.num_negatives=2",
        ),
    ),
}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.train_mjx",
        description="Train ReCAPA on MJX household demonstrations and evaluate it with the "
        "three-tier inference correction on and off.",
    )
    p.add_argument(
        "--preset", default="default", choices=sorted(PRESETS), help="configuration preset"
    )
    p.add_argument(
        "--out", default=None, help="results folder (default results/train_mjx_<preset>)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of demos, training and evaluation")
    p.add_argument("--demos", type=int, default=None, help="number of expert episodes")
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation episodes per run")
    p.add_argument("--min-horizon", type=int, default=None)
    p.add_argument("--max-horizon", type=int, default=None)
    p.add_argument("--num-objects", type=int, default=None)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a model/loss/train field, e.g. --set train.stage2_steps=300 (repeatable)",
    )
    p.add_argument(
        "--correction",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a CorrectionConfig field, e.g. --correction top_k=3",
    )
    p.add_argument(
        "--inject-prob",
        type=float,
        default=0.0,
        help="per-step probability of an injected wrong action during evaluation",
    )
    p.add_argument("--resamples", type=int, default=1000, help="bootstrap resamples for CIs")
    p.add_argument(
        "--per-tier",
        action="store_true",
        help="also evaluate each correction tier alone (diagnosis of the correction)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def held_out_split(episodes, num_demos: int):
    """The main job's split: the last tenth (at least 2) of the demonstrations is held
    out for the offline accuracies. -> (train episodes, held-out episodes)."""
    import jax

    n_hold = max(2, num_demos // 10)
    return (
        jax.tree.map(lambda x: x[:-n_hold], episodes),
        jax.tree.map(lambda x: x[-n_hold:], episodes),
    )


def _parse_scalar(text: str, current):
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {text!r}")
    return type(current)(text)


def build_run(args):
    """Validate every option before any work starts. -> dict of configs."""
    from recapa_jax import envs
    from recapa_jax.envs import tasks
    from recapa_jax.inference import CorrectionConfig
    from recapa_jax.train.config import get_config

    preset = PRESETS[args.preset]
    env_kw = dict(preset["env"])
    for name in ("min_horizon", "max_horizon", "num_objects"):
        v = getattr(args, name)
        if v is not None:
            env_kw[name] = v
    train_env = envs.make_config("household", templates="train", **env_kw)
    eval_env = dataclasses.replace(train_env, templates="all")
    demos = args.demos if args.demos is not None else preset["demos"]
    n_eval = args.eval_episodes if args.eval_episodes is not None else preset["eval_episodes"]
    if demos < 4:
        raise SystemExit(f"error: --demos must be >= 4, got {demos}")
    if n_eval < 2:
        raise SystemExit(f"error: --eval-episodes must be >= 2, got {n_eval}")
    if not 0.0 <= args.inject_prob <= 1.0:
        raise SystemExit(f"error: --inject-prob must be in [0, 1], got {args.inject_prob}")
    train_preset = "paper" if args.preset == "paper" else "default"
    # the preset's own overrides first, so that --set wins
    overrides = [*preset.get("overrides", ()), *args.set]
    cfg = get_config(train_preset, overrides)
    probe = envs.HouseholdEnv(train_env)
    cfg = cfg.replace(
        model=dataclasses.replace(
            cfg.model,
            obs_dim=probe.observation_size,
            num_actions=probe.num_actions,
            vocab_size=tasks.VOCAB_SIZE,
            max_text_len=max(train_env.prompt_len, tasks.SUBGOAL_TEXT_LEN),
        ),
        train=dataclasses.replace(cfg.train, seed=args.seed, progress=not args.quiet),
    )
    cc = CorrectionConfig()
    fields = {f.name: f for f in dataclasses.fields(CorrectionConfig)}
    for item in args.correction:
        if "=" not in item:
            raise SystemExit(f"error: --correction expects FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        if k not in fields:
            raise SystemExit(
                f"error: unknown correction field {k!r}; expected one of {sorted(fields)}"
            )
        try:
            cc = dataclasses.replace(cc, **{k: _parse_scalar(v, getattr(cc, k))})
        except ValueError as e:
            raise SystemExit(f"error: --correction {item}: {e}") from None
    out = args.out or os.path.join("results", f"train_mjx_{args.preset}")
    return dict(
        train_env=train_env,
        eval_env=eval_env,
        demos=demos,
        n_eval=n_eval,
        cfg=cfg,
        correction=cc,
        out=out,
        demo_chunk=preset["demo_chunk"],
        probe=probe,
    )


def _fmt(d):
    if d is None or d.get("value") is None:
        return "n/a"
    lo, hi = d["ci"]
    return f"{d['value']:.3f} [{lo:.3f}, {hi:.3f}]"


def write_markdown(path, summaries, metric_dicts, offline, wall):
    lines = ["# ReCAPA on the MJX household suite", ""]
    lines.append(
        f"Wall time: {wall:.0f} s. Offline accuracies on held-out expert steps: "
        + ", ".join(f"{k} {v:.3f}" for k, v in offline.items() if isinstance(v, float))
    )
    lines.append("")
    runs = list(summaries)
    lines.append("| | " + " | ".join(runs) + " |")
    lines.append("|---|" + "---|" * len(runs))
    lines.append(
        "| success rate | " + " | ".join(_fmt(summaries[r]["overall"]) for r in runs) + " |"
    )
    for split in ("seen", "held_out"):
        lines.append(
            f"| SR, {split} templates | "
            + " | ".join(_fmt(summaries[r]["by_template"][split]) for r in runs)
            + " |"
        )
    fams = sorted({f for r in runs for f in summaries[r]["by_family"]})
    for f in fams:
        lines.append(
            f"| SR, {f} | "
            + " | ".join(_fmt(summaries[r]["by_family"].get(f)) for r in runs)
            + " |"
        )
    hs = sorted({h for r in runs for h in summaries[r]["by_horizon"]}, key=int)
    for h in hs:
        lines.append(
            f"| SR, horizon {h} | "
            + " | ".join(_fmt(summaries[r]["by_horizon"].get(h)) for r in runs)
            + " |"
        )
    for level in ("action", "subgoal"):
        for k in ("1", "3", "5", "10"):
            lines.append(
                f"| EPR_{k} ({level}) | "
                + " | ".join(_fmt(metric_dicts[r][level]["epr"].get(k)) for r in runs)
                + " |"
            )
        lines.append(
            f"| PAC slope ({level}) | "
            + " | ".join(_fmt(metric_dicts[r][level]["pac_slope"]) for r in runs)
            + " |"
        )
        lines.append(
            f"| AUC-PAC_5 ({level}) | "
            + " | ".join(_fmt(metric_dicts[r][level]["auc_pac"].get("5")) for r in runs)
            + " |"
        )
    for tag in summaries[runs[0]]["failure_taxonomy"]:
        lines.append(
            f"| failures: {tag} | "
            + " | ".join(str(summaries[r]["failure_taxonomy"][tag]) for r in runs)
            + " |"
        )
    text = "\n".join(lines) + "\n"
    with open(path, "w") as f:
        f.write(text)
    return text


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        run = build_run(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t_start = time.time()
    import jax
    import numpy as np

    from recapa_jax import evaluation, plots, rollout
    from recapa_jax import metrics as M
    from recapa_jax.data import demos as demos_lib
    from recapa_jax.data.negatives import make_hard_negatives
    from recapa_jax.envs import HouseholdEnv
    from recapa_jax.inference import make_policy
    from recapa_jax.train.evaluate import evaluate
    from recapa_jax.train.loop import train
    from recapa_jax.train.sharding import make_mesh

    out = run["out"]
    os.makedirs(out, exist_ok=True)
    cfg = run["cfg"]
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(
            {
                "experiment": cfg.to_dict(),
                "train_env": dataclasses.asdict(run["train_env"]),
                "eval_env": dataclasses.asdict(run["eval_env"]),
                "correction": dataclasses.asdict(run["correction"]),
                "demos": run["demos"],
                "eval_episodes": run["n_eval"],
                "seed": args.seed,
                "inject_prob": args.inject_prob,
                "preset": args.preset,
                "devices": [str(d) for d in jax.devices()],
            },
            f,
            indent=2,
        )
    progress = not args.quiet
    # 1. demonstrations (held-out tenth for the offline accuracies)
    print(f"[1/4] expert demonstrations: {run['demos']} episodes", flush=True)
    env = run["probe"]
    eps = demos_lib.generate_demos(
        env, run["demos"], seed=args.seed, chunk=run["demo_chunk"], progress=progress
    )
    demos_lib.save_demos(os.path.join(out, "demos.npz"), eps, run["train_env"], args.seed)
    train_eps, held_eps = held_out_split(eps, run["demos"])
    print(
        f"      oracle success {float(np.mean(eps.success)):.3f}, mean length "
        f"{float(np.mean(eps.lengths)):.1f} steps",
        flush=True,
    )
    # 2. training (stage 1 + stage 2)
    print(
        f"[2/4] training: stage 1 {cfg.train.stage1_steps} + stage 2 "
        f"{cfg.train.stage2_total} steps",
        flush=True,
    )
    result = train(cfg, train_eps, neg_fn=make_hard_negatives, workdir=out)
    params = result.params
    offline = evaluate(
        params, result.model, jax.tree.map(jax.numpy.asarray, held_eps), max_anchors=2048
    )
    offline = {k: float(v) for k, v in offline.items() if np.ndim(v) == 0}
    print(
        "      held-out expert steps: " + ", ".join(f"{k}={v:.3f}" for k, v in offline.items()),
        flush=True,
    )
    # 3. evaluation rollouts, correction on and off, same tasks and seeds
    print(f"[3/4] evaluation: {run['n_eval']} held-out tasks x 2 runs", flush=True)
    eval_env = HouseholdEnv(run["eval_env"])
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(10_000 + args.seed), i))(
        np.arange(run["n_eval"])
    )
    runs = {"correction_on": run["correction"], "correction_off": run["correction"].off()}
    if args.per_tier:
        off = run["correction"].off()
        for tier in ("action", "subgoal", "trajectory"):
            runs[f"only_{tier}_tier"] = dataclasses.replace(off, **{f"use_{tier}_tier": True})
    logs, summaries, metric_results = {}, {}, {}
    inj = rollout.Injection(prob=args.inject_prob)
    # several local devices: split the evaluation episodes over them (data parallel)
    n_dev = jax.local_device_count()
    mesh = make_mesh(jax.local_devices()) if n_dev > 1 and run["n_eval"] % n_dev == 0 else None
    if n_dev > 1 and mesh is None:
        print(
            f"      note: {run['n_eval']} episodes do not split over {n_dev} devices; "
            "the rollout runs on one",
            flush=True,
        )
    for name, cc in runs.items():
        t0 = time.time()
        runner = rollout.make_runner(
            eval_env, make_policy(params, result.model, cc), eval_env.max_steps, inj, mesh
        )
        lg = jax.tree.map(np.asarray, runner(keys))
        logs[name] = lg
        np.savez_compressed(
            os.path.join(out, f"logs_{name}.npz"), **{k: v for k, v in _flatten(lg).items()}
        )
        table = evaluation.step_table(lg)
        _write_jsonl(os.path.join(out, f"steps_{name}.jsonl"), table)
        summaries[name] = evaluation.success_summary(lg, seed=args.seed)
        metric_results[name] = M.metrics_from_steps(
            table,
            label=name,
            n_resamples=args.resamples,
            seed=args.seed + list(runs).index(name),
            warn=False,
        )
        print(
            f"      {name}: success {summaries[name]['overall']['value']:.3f} "
            f"({time.time() - t0:.0f} s)",
            flush=True,
        )
    # 4. reports
    print("[4/4] writing results", flush=True)
    metric_dicts = {k: v.to_dict() for k, v in metric_results.items()}
    comparison = M.compare(metric_results["correction_off"], metric_results["correction_on"])
    grouped = {}
    for name in runs:
        table = evaluation.step_table(logs[name])
        g = M.group_metrics(table, by="horizon", n_resamples=200, seed=args.seed, warn=False)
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
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(payload, f, indent=2, default=_json_default)
    plots.plot_success_vs_horizon(summaries, os.path.join(out, "success_vs_horizon.png"))
    M.plot_curves(
        [metric_results[r] for r in runs], os.path.join(out, "epr_pac_vs_k.png"), labels=list(runs)
    )
    plots.plot_pac_vs_length(grouped, os.path.join(out, "pac_vs_length.png"))
    on = logs["correction_on"]
    ep = (
        int(np.argmax(np.asarray(on.error_action).sum(-1) > 0))
        if np.asarray(on.error_action).any()
        else 0
    )
    plots.plot_correction_trace(on, ep, os.path.join(out, "correction_trace.png"))
    text = write_markdown(os.path.join(out, "results.md"), summaries, metric_dicts, offline, wall)
    print(text)
    print(f"results in {out}/ ({wall:.0f} s)")
    return 0


def _flatten(lg) -> dict:
    d = {}
    for f in dataclasses.fields(lg):
        v = getattr(lg, f.name)
        if isinstance(v, dict):
            for k, x in v.items():
                d[f"extras.{k}"] = np.asarray(x)
        else:
            d[f.name] = np.asarray(v)
    return d


def _write_jsonl(path, table):
    import numpy as np

    keys = list(table)
    cols = [np.asarray(table[k]).tolist() for k in keys]
    with open(path, "w") as f:
        for row in zip(*cols, strict=True):
            f.write(json.dumps(dict(zip(keys, row, strict=True))) + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


if __name__ == "__main__":
    sys.exit(main())
