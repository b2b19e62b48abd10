"""The paper's ablation tables on the MJX household suite: every variant of
:mod:`recapa_jax.variants` trained and evaluated on the same demonstrations and the
same evaluation tasks, over several seeds.

    python -m experiments.ablations --variants levels --seeds 3
    python -m experiments.ablations --variants hpcc_full,only_pred --preset tiny --seeds 1
    python -m experiments.ablations --help

Per seed, the expert demonstrations are generated once and shared by every variant;
the evaluation tasks are the same reset keys as in :mod:`experiments.train_mjx`
(``fold_in(PRNGKey(10_000 + seed), i)``) for every variant. Specs with identical
training (e.g. HPCC-Full, Alignment-Full, joint, Only Prediction) train once per
seed and process; specs with identical training and correction evaluate once.

Resumable: ``<out>/runs/<variant>_seed<seed>.json`` marks a finished pair and is
never recomputed (training checkpoints also go to ``<out>/train/``).

Outputs in ``--out`` (default ``results/ablations_<preset>``): ``config.json``,
``runs/*.json`` (per pair), ``summary.json``, ``tables.md`` (one table per group in
the paper's row order: success rate, EPR_10 and AUC-PAC_5 at the action and the
subgoal level, mean and 95% CI over seeds), ``sr_vs_horizon_<group>.png`` and
``epr_vs_k_<group>.png`` (all variants of a group, shaded 95% CIs across seeds).

Confidence intervals over seeds are Student-t intervals: mean +- t_{0.975, n-1} s /
sqrt(n) over the n seeds with a value (none with one seed).

PPO (``ppo``) trains brax PPO on the same environment with the shaped reward and the
task in the observation (``shaped_reward``, ``task_in_obs``), with a step budget equal
to the environment steps in the training demonstrations (brax rounds it up to whole
training steps; both numbers are in the run's JSON), and is evaluated on the same
evaluation keys through :func:`recapa_jax.rollout.make_runner`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

from experiments import train_mjx

EPR_KS = tuple(range(1, 11))
PAC_WINDOW = "5"
LEVELS = ("action", "subgoal")


def parse_args(argv=None) -> argparse.Namespace:
    from recapa_jax import variants as V

    p = argparse.ArgumentParser(
        prog="python -m experiments.ablations",
        description="Train and evaluate the paper's ablation variants and baselines on the "
        "same demonstrations and evaluation tasks over several seeds; writes one table "
        "per group (markdown + JSON) and SR-vs-horizon / EPR-vs-k plots.",
        epilog="variants: "
        + ", ".join(V.SPECS)
        + ". groups: "
        + "; ".join(f"{g} = {','.join(n)}" for g, n in V.GROUPS.items()),
    )
    p.add_argument(
        "--variants",
        default="all",
        help="'all', a group name, or a comma list of variant/group names (default all)",
    )
    p.add_argument("--seeds", type=int, default=3, help="number of seeds 0..N-1 (default 3)")
    p.add_argument(
        "--preset",
        default="default",
        choices=sorted(train_mjx.PRESETS),
        help="experiments.train_mjx preset",
    )
    p.add_argument(
        "--out", default=None, help="results folder (default results/ablations_<preset>)"
    )
    p.add_argument("--demos", type=int, default=None, help="expert episodes per seed")
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation episodes per run")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a model/loss/train field of every variant (repeatable)",
    )
    p.add_argument(
        "--correction",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a CorrectionConfig field of the base correction (repeatable)",
    )
    p.add_argument(
        "--hiro-interval",
        type=int,
        default=0,
        help="HIRO's open-loop subgoal interval in steps (default: the mean expert "
        "steps per subgoal in the seed's demonstrations)",
    )
    p.add_argument(
        "--ppo-set",
        action="append",
        default=[],
        metavar="ARG=VALUE",
        help="override a brax ppo.train argument (int/float/bool), e.g. num_envs=64",
    )
    p.add_argument(
        "--resamples",
        type=int,
        default=1000,
        help="bootstrap resamples of the per-run EPR/PAC estimates",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        args.names = V.resolve(args.variants)
    except ValueError as e:
        p.error(str(e))
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.hiro_interval < 0:
        p.error(f"--hiro-interval must be >= 0, got {args.hiro_interval}")
    return args


def _ppo_overrides(items) -> dict:
    from recapa_jax.baselines.ppo import DEFAULT_PPO

    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"error: --ppo-set expects ARG=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        cur = DEFAULT_PPO.get(k)
        if isinstance(cur, bool) or v.lower() in ("true", "false"):
            out[k] = v.lower() in ("1", "true", "yes", "on")
        else:
            try:
                out[k] = int(v)
            except ValueError:
                try:
                    out[k] = float(v)
                except ValueError:
                    raise SystemExit(
                        f"error: --ppo-set {item}: expected a number or bool"
                    ) from None
    return out


def build(args) -> dict:
    """Validate every option and every selected variant's config before any work."""
    from recapa_jax import variants as V

    def run_for(seed):
        targs = train_mjx.parse_args(["--preset", args.preset, "--seed", str(seed), "--quiet"])
        targs.demos, targs.eval_episodes = args.demos, args.eval_episodes
        targs.set, targs.correction = list(args.set), list(args.correction)
        return train_mjx.build_run(targs)

    try:
        runs = {s: run_for(s) for s in range(args.seeds)}
        specs = [V.get(n) for n in args.names]
        for s in specs:
            if s.kind == "recapa":
                s.experiment_config(runs[0]["cfg"])
            s.correction_config(runs[0]["correction"])
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    out = args.out or os.path.join("results", f"ablations_{args.preset}")
    return dict(runs=runs, specs=specs, out=out, ppo=_ppo_overrides(args.ppo_set))


def _run_path(out, name, seed):
    return os.path.join(out, "runs", f"{name}_seed{seed}.json")


def _write_json(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=train_mjx._json_default)
    os.replace(tmp, path)  # atomic: a killed run leaves no half-written marker


def _evaluate_logs(logs, label, seed, resamples):
    from recapa_jax import evaluation
    from recapa_jax import metrics as M

    table = evaluation.step_table(logs)
    summ = evaluation.success_summary(logs, seed=seed)
    res = M.metrics_from_steps(table, label=label, n_resamples=resamples, seed=seed, warn=False)
    md = res.to_dict()
    keep = {
        k: summ[k]
        for k in (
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
        if k in summ
    }
    return {"success": keep, "metrics": {lv: md[lv] for lv in LEVELS if lv in md}}


class _SeedContext:
    """Demonstrations, evaluation keys and caches of one seed (built lazily)."""

    def __init__(self, seed, run, out, args, ppo_kw):
        self.seed, self.run, self.out, self.args, self.ppo_kw = seed, run, out, args, ppo_kw
        self._data = None
        self.trained = {}  # training_key -> (params, model, info)
        self.evaluated = {}  # equivalence_key -> result payload

    def data(self):
        if self._data is None:
            import jax

            from recapa_jax.data import demos as demos_lib
            from recapa_jax.envs import HouseholdEnv

            run = self.run
            eps = demos_lib.generate_demos(
                run["probe"], run["demos"], seed=self.seed, chunk=run["demo_chunk"], progress=False
            )
            train_eps, _ = train_mjx.held_out_split(eps, run["demos"])
            lengths = np.asarray(train_eps.lengths)
            subgoals = np.asarray(train_eps.num_subgoals)
            base = jax.random.PRNGKey(10_000 + self.seed)  # as experiments.train_mjx
            keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(np.arange(run["n_eval"]))
            self._data = dict(
                train_eps=train_eps,
                keys=keys,
                eval_env=HouseholdEnv(run["eval_env"]),
                demo_env_steps=int(lengths.sum()),
                oracle_success=float(np.mean(np.asarray(eps.success))),
                hiro_interval=self.args.hiro_interval
                or max(1, int(round(lengths.sum() / max(subgoals.sum(), 1)))),
            )
        return self._data

    def correction_for(self, spec):
        cc = spec.correction_config(self.run["correction"])
        if cc.fixed_subgoal_interval > 0:  # open-loop schedule: the data-derived interval
            cc = dataclasses.replace(cc, fixed_subgoal_interval=self.data()["hiro_interval"])
        return cc

    def result(self, spec) -> dict:
        from recapa_jax import variants as V

        cfg = self.run["cfg"]
        if spec.kind == "ppo":
            return self._ppo(spec)
        cc = self.correction_for(spec)
        ekey = V.equivalence_key(spec, cfg, cc)
        if ekey in self.evaluated:
            return {**self.evaluated[ekey], "shared_with": self.evaluated[ekey]["variant"]}
        res = self._recapa(spec, cc)
        self.evaluated[ekey] = res
        return res

    def _recapa(self, spec, cc):
        import jax

        from recapa_jax import rollout
        from recapa_jax import variants as V
        from recapa_jax.data.negatives import make_hard_negatives
        from recapa_jax.inference import make_policy
        from recapa_jax.train.loop import train

        d = self.data()
        cfg = spec.experiment_config(self.run["cfg"])
        tkey = V.training_key(spec, self.run["cfg"])
        t0 = time.time()
        if tkey not in self.trained:
            workdir = os.path.join(self.out, "train", f"{cfg.variant}_seed{self.seed}")
            r = train(cfg, d["train_eps"], neg_fn=make_hard_negatives, workdir=workdir)
            self.trained[tkey] = (r.params, r.model, {"variant": cfg.variant, "workdir": workdir})
        params, model, tinfo = self.trained[tkey]
        t_train = time.time() - t0
        eval_env = d["eval_env"]
        runner = rollout.make_runner(
            eval_env,
            make_policy(params, model, cc),
            eval_env.max_steps,
            rollout.Injection(prob=0.0),
        )
        logs = jax.tree.map(np.asarray, runner(d["keys"]))
        out = _evaluate_logs(logs, spec.name, self.seed, self.args.resamples)
        out.update(
            variant=spec.name,
            train_variant=spec.train_variant,
            trained_as=tinfo["variant"],
            experiment=cfg.to_dict(),
            correction=dataclasses.asdict(cc),
            train_seconds=t_train,
            eval_seconds=time.time() - t0 - t_train,
        )
        return out

    def _ppo(self, spec):
        import jax

        from recapa_jax import rollout
        from recapa_jax.baselines import ppo as P

        d = self.data()
        train_env = dataclasses.replace(self.run["train_env"], shaped_reward=True, task_in_obs=True)
        eval_cfg = dataclasses.replace(self.run["eval_env"], shaped_reward=True, task_in_obs=True)
        kw = {"num_evals": 1, **self.ppo_kw}
        per_step = (
            kw.get("batch_size", P.DEFAULT_PPO["batch_size"])
            * kw.get("unroll_length", P.DEFAULT_PPO["unroll_length"])
            * kw.get("num_minibatches", P.DEFAULT_PPO["num_minibatches"])
        )
        budget = d["demo_env_steps"]
        t0 = time.time()
        make_pol, params, ppo_metrics = P.train_ppo(
            train_env, num_timesteps=budget, seed=self.seed, **kw
        )
        t_train = time.time() - t0
        env = P.resolve_env(eval_cfg)
        runner = rollout.make_runner(env, P.ppo_policy(env, make_pol, params), env.max_steps)
        logs = jax.tree.map(np.asarray, runner(d["keys"]))
        out = _evaluate_logs(logs, spec.name, self.seed, self.args.resamples)
        out.update(
            variant=spec.name,
            train_variant=None,
            ppo_step_budget=budget,
            ppo_env_steps_trained=int(math.ceil(budget / per_step) * per_step),
            ppo_kwargs={**P.DEFAULT_PPO, **kw},
            ppo_train_metrics=ppo_metrics,
            train_seconds=t_train,
            eval_seconds=time.time() - t0 - t_train,
        )
        return out


# ---- aggregation over seeds ----------------------------------------------------------------
def t_interval(values, confidence: float = 0.95) -> dict:
    """Mean and Student-t CI over seeds; values may hold None (skipped)."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    n = int(x.size)
    if n == 0:
        return {"mean": None, "ci": [None, None], "n": 0}
    m = float(x.mean())
    if n == 1:
        return {"mean": m, "ci": [None, None], "n": 1}
    h = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return {"mean": m, "ci": [m - h, m + h], "n": n}


def _val(d):
    return None if d is None else d.get("value")


def aggregate(per_seed: list[dict]) -> dict:
    """per-seed run payloads of one variant -> means and CIs over seeds."""
    agg = {"seeds": [r["seed"] for r in per_seed]}
    agg["success_rate"] = t_interval([_val(r["success"]["overall"]) for r in per_seed])
    hs = sorted({h for r in per_seed for h in r["success"]["by_horizon"]}, key=int)
    agg["sr_by_horizon"] = {
        h: t_interval([_val(r["success"]["by_horizon"].get(h)) for r in per_seed]) for h in hs
    }
    for lv in LEVELS:
        agg[f"epr_{lv}"] = {
            str(k): t_interval(
                [_val(r["metrics"].get(lv, {}).get("epr", {}).get(str(k))) for r in per_seed]
            )
            for k in EPR_KS
        }
        agg[f"auc_pac5_{lv}"] = t_interval(
            [_val(r["metrics"].get(lv, {}).get("auc_pac", {}).get(PAC_WINDOW)) for r in per_seed]
        )
    return agg


def _cell(d, digits=3):
    if d is None or d["mean"] is None:
        return "n/a"
    if d["ci"][0] is None:
        return f"{d['mean']:.{digits}f}"
    return f"{d['mean']:.{digits}f} [{d['ci'][0]:.{digits}f}, {d['ci'][1]:.{digits}f}]"


COLUMNS = (
    ("SR", lambda a: a["success_rate"]),
    ("EPR_10 (action)", lambda a: a["epr_action"]["10"]),
    ("EPR_10 (subgoal)", lambda a: a["epr_subgoal"]["10"]),
    ("AUC-PAC_5 (action)", lambda a: a["auc_pac5_action"]),
    ("AUC-PAC_5 (subgoal)", lambda a: a["auc_pac5_subgoal"]),
)


def write_tables(path, groups: dict, summary: dict, notes: list[str]) -> str:
    from recapa_jax import variants as V

    lines = ["# ReCAPA ablations on the MJX household suite", ""]
    lines += [f"- {n}" for n in notes] + [""]
    for g, names in groups.items():
        lines += [f"## {V.GROUP_TITLES.get(g, g)}", ""]
        lines.append("| Method | seeds | " + " | ".join(c for c, _ in COLUMNS) + " |")
        lines.append("|---|---|" + "---|" * len(COLUMNS))
        for n in names:
            a = summary[n]
            lines.append(
                f"| {V.SPECS[n].label} | {len(a['seeds'])} | "
                + " | ".join(_cell(fn(a)) for _, fn in COLUMNS)
                + " |"
            )
        lines.append("")
    text = "\n".join(lines)
    with open(path, "w") as f:
        f.write(text)
    return text


def _band(ax, x, ds, label):
    m = np.array([np.nan if d["mean"] is None else d["mean"] for d in ds], float)
    lo = np.array([np.nan if d["ci"][0] is None else d["ci"][0] for d in ds], float)
    hi = np.array([np.nan if d["ci"][1] is None else d["ci"][1] for d in ds], float)
    (line,) = ax.plot(x, m, marker="o", label=label)
    if np.isfinite(lo).any():
        ax.fill_between(x, lo, hi, alpha=0.2, color=line.get_color())


def plot_group(out, group, names, summary) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from recapa_jax import variants as V

    paths = []
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for n in names:
        by_h = summary[n]["sr_by_horizon"]
        hs = sorted(by_h, key=int)
        _band(ax, [int(h) for h in hs], [by_h[h] for h in hs], V.SPECS[n].label)
    hs_all = sorted({int(h) for n in names for h in summary[n]["sr_by_horizon"]})
    if hs_all:
        ax.set_xticks(hs_all)
    ax.set_xlabel("horizon (subgoals)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{V.GROUP_TITLES.get(group, group)}: mean, 95% t-CI over seeds", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(os.path.join(out, f"sr_vs_horizon_{group}.png"))
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, lv in zip(axes, LEVELS, strict=True):
        for n in names:
            e = summary[n][f"epr_{lv}"]
            _band(ax, list(EPR_KS), [e[str(k)] for k in EPR_KS], V.SPECS[n].label)
        ax.set_title(f"{lv} level", fontsize=9)
        ax.set_xticks(list(EPR_KS))
        ax.set_xlabel("k (steps after the first error)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("EPR_k")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{V.GROUP_TITLES.get(group, group)}: mean, 95% t-CI over seeds", fontsize=8)
    fig.tight_layout()
    paths.append(os.path.join(out, f"epr_vs_k_{group}.png"))
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def main(argv=None) -> int:
    args = parse_args(argv)
    plan = build(args)
    out, specs, runs = plan["out"], plan["specs"], plan["runs"]
    os.makedirs(os.path.join(out, "runs"), exist_ok=True)
    t_start = time.time()
    from tqdm.auto import tqdm

    pairs = [(s, seed) for seed in range(args.seeds) for s in specs]
    todo = [(s, seed) for s, seed in pairs if not os.path.exists(_run_path(out, s.name, seed))]
    print(
        f"{len(pairs)} variant x seed pairs, {len(pairs) - len(todo)} already done, "
        f"{len(todo)} to run -> {out}",
        flush=True,
    )
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(
            {
                "argv": list(sys.argv[1:] if argv is None else argv),
                "variants": args.names,
                "seeds": args.seeds,
                "preset": args.preset,
                "base_experiment": runs[0]["cfg"].to_dict(),
                "base_correction": dataclasses.asdict(runs[0]["correction"]),
                "train_env": dataclasses.asdict(runs[0]["train_env"]),
                "eval_env": dataclasses.asdict(runs[0]["eval_env"]),
                "demos": runs[0]["demos"],
                "eval_episodes": runs[0]["n_eval"],
            },
            f,
            indent=1,
        )
    contexts = {}
    bar = tqdm(todo, desc="variant x seed", disable=args.quiet, dynamic_ncols=True)
    for spec, seed in bar:
        bar.set_postfix_str(f"{spec.name} seed {seed}")
        ctx = contexts.get(seed)
        if ctx is None:
            ctx = contexts[seed] = _SeedContext(seed, runs[seed], out, args, plan["ppo"])
        t0 = time.time()
        res = ctx.result(spec)
        d = ctx.data()
        payload = {
            **res,
            "variant": spec.name,
            "label": spec.label,
            "group": spec.group,
            "kind": spec.kind,
            "seed": seed,
            "demo_env_steps": d["demo_env_steps"],
            "oracle_demo_success": d["oracle_success"],
            "wall_seconds": time.time() - t0,
        }
        _write_json(_run_path(out, spec.name, seed), payload)
        if args.quiet:
            print(
                f"  {spec.name} seed {seed}: success {payload['success']['overall']['value']:.3f}",
                flush=True,
            )
    bar.close()
    # ---- report over every finished pair of the selection --------------------------------
    per_variant = {}
    for spec, seed in pairs:
        with open(_run_path(out, spec.name, seed)) as f:
            per_variant.setdefault(spec.name, []).append(json.load(f))
    summary = {n: aggregate(rs) for n, rs in per_variant.items()}
    groups = {}
    for s in specs:
        groups.setdefault(s.group, []).append(s.name)
    ppo_runs = per_variant.get("ppo", [])
    notes = [
        f"Preset `{args.preset}`, seeds {list(range(args.seeds))}; "
        f"{runs[0]['demos']} demonstrations and {runs[0]['n_eval']} evaluation tasks per seed, "
        "the same for every variant.",
        "Cells: mean [95% CI] over seeds, Student-t interval (no CI with one seed). "
        "EPR_10 and AUC-PAC_5 from recapa_jax.metrics on each run's step logs.",
    ]
    if ppo_runs:
        notes.append(
            "PPO step budget = env steps in the training demonstrations: "
            + ", ".join(
                f"seed {r['seed']}: {r['ppo_step_budget']} "
                f"(brax trained {r['ppo_env_steps_trained']})"
                for r in ppo_runs
            )
            + "; shaped reward, task in the observation."
        )
    hiro = per_variant.get("hiro", [])
    if hiro:
        notes.append(
            "HIRO open-loop subgoal interval: "
            + ", ".join(
                f"seed {r['seed']}: {r['correction']['fixed_subgoal_interval']}" for r in hiro
            )
            + " steps."
        )
    table_text = write_tables(os.path.join(out, "tables.md"), groups, summary, notes)
    plots = []
    for g, names in groups.items():
        plots += plot_group(out, g, names, summary)
    _write_json(
        os.path.join(out, "summary.json"),
        {
            "ci": "95% Student-t interval over seeds",
            "groups": groups,
            "labels": {n: v.label for n, v in ((s.name, s) for s in specs)},
            "variants": summary,
            "notes": notes,
            "plots": [os.path.basename(p) for p in plots],
        },
    )
    print(table_text)
    print(f"results in {out}/ ({time.time() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
