"""The paper's ablation tables on the MJX household suite: every variant of
:mod:`recapa_jax.variants` trained and evaluated on the same demonstrations and the same
evaluation tasks, over several seeds (:mod:`recapa_jax.sweep`).

    python -m experiments.ablations --variants levels --seeds 3
    python -m experiments.ablations --variants hpcc_full,only_pred --preset tiny --seeds 1
    python -m experiments.ablations --help

Outputs in ``--out`` (default ``results/ablations_<preset>``): ``config.json``,
``runs/*.json`` (one per variant x seed, resumable), ``summary.json``, ``tables.md`` (one
table per group in the paper's row order: success rate with a two-level bootstrap
interval over seeds and tasks, its paired difference to the group's full model on the
same tasks and seeds, EPR_10 and AUC-PAC_5 at the action and the subgoal level over the
pooled episodes, undefined below their support rules), ``sr_vs_horizon_<group>.png`` and
``epr_vs_k_<group>.png`` (all variants of a group, shaded CIs).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from recapa_jax import cli, compile_cache, files, run_lock, sweep
from recapa_jax import variants as V
from recapa_jax.errors import DEBUG_HELP, run_cli
from recapa_jax.reporting import ablations as report


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.ablations",
        description="Train and evaluate the paper's ablation variants and baselines on the "
        "same demonstrations and evaluation tasks over several seeds; writes one table "
        "per group (markdown + JSON) and SR-vs-horizon / EPR-vs-k plots.",
        epilog="variants: "
        + ", ".join(V.VARIANTS)
        + ". groups: "
        + "; ".join(f"{g} = {','.join(n)}" for g, n in V.GROUPS.items())
        + ". HIRO's open-loop subgoal interval defaults to the mean expert steps per "
        "subgoal of each seed's demonstrations; set it with --set "
        "correction.fixed_subgoal_interval=N. PPO's brax arguments: --set ppo.FIELD=VALUE. "
        + DEBUG_HELP,
    )
    p.add_argument(
        "--variants",
        default="all",
        help="'all', a group name, or a comma list of variant/group names (default all)",
    )
    p.add_argument("--seeds", type=int, default=3, help="number of seeds 0..N-1 (default 3)")
    cli.add_experiment_arguments(p, shorthands=("demos", "eval_episodes", "resamples"))
    p.add_argument(
        "--out", default=None, help="results folder (default results/ablations_<preset>)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a results folder of another configuration (moved to OUT/.replaced-<time>/)",
    )
    args = p.parse_args(argv)
    try:
        args.names = V.resolve(args.variants)
    except ValueError as e:
        p.error(str(e))
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    return args


def build(args) -> dict[int, dict]:
    """Every selected variant's config for every seed, validated before any work."""
    return {
        seed: {name: cli.config_from_args(args, variant=name, seed=seed) for name in args.names}
        for seed in range(args.seeds)
    }


def main(argv=None) -> int:
    return run_cli(_main, argv)


def _main(argv) -> int:
    args = parse_args(argv)
    configs = build(args)
    out = args.out or os.path.join("results", f"ablations_{args.preset}")
    # the folder's identity: the base (full-model) config; variants and seeds are additive
    # (each pair has its own finished marker under runs/)
    base = cli.config_from_args(args, variant="full", seed=0)
    base = base.replace(seed=-1, train=base.train.replace(seed=-1))
    with run_lock.hold(out):
        return _run(args, argv, configs, base, out)


def _run(args, argv, configs, base, out) -> int:
    cli.claim_folder("experiments.ablations", {"base": base}, out, args.overwrite, print)
    compile_cache.enable()

    t_start = time.time()
    first = configs[0][args.names[0]]
    files.write_json(
        os.path.join(out, "config.json"),
        {
            "argv": list(sys.argv[1:] if argv is None else argv),
            "variants": args.names,
            "seeds": args.seeds,
            "preset": args.preset,
            "configs_seed0": {n: c.to_dict() for n, c in configs[0].items()},
        },
        indent=1,
    )
    pairs = sweep.run_pairs(
        configs, out, progress=not args.quiet, echo=lambda s: print(s, flush=True)
    )
    per_variant = sweep.load_runs(out, pairs)
    text = report.write_report(out, per_variant, args.names, first, args.seeds)
    print(text)
    print(f"results in {out}/ ({time.time() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
