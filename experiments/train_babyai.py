"""The main job on a BabyAI level: bot demonstrations -> stage 1 -> stage 2 -> evaluation
with and without the three-tier correction -> results folder and summary table.

    python -m experiments.train_babyai --level BabyAI-GoToSeq-v0        # CPU preset
    python -m experiments.train_babyai --preset babyai_gpu --level BabyAI-SynthSeq-v0
    python -m experiments.train_babyai --set eval.regimes=clean,injection,markers
    python -m experiments.train_babyai --help

The run is :func:`recapa_jax.pipeline.run_main_job` on the ``babyai`` suite
(:mod:`recapa_jax.suites.babyai`); this script only parses arguments. Outputs in
``--out`` (default ``results/train_babyai_<level>_<preset>``) are listed there.
"""

from __future__ import annotations

import argparse
import os
import sys

from recapa_jax import cli, compile_cache
from recapa_jax.config import PRESETS
from recapa_jax.errors import DEBUG_HELP, UsageError, run_cli

BABYAI_PRESETS = ("babyai", "babyai_gpu", "babyai_tiny")
SHORTHANDS = ("demos", "eval_episodes", "inject_prob", "resamples")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.train_babyai",
        description="Train ReCAPA on BabyAI bot demonstrations of one level and evaluate it "
        "with the three-tier inference correction on and off.",
        epilog=DEBUG_HELP,
    )
    cli.add_experiment_arguments(p, shorthands=SHORTHANDS)
    p.set_defaults(preset="babyai")
    p.add_argument(
        "--level",
        default=None,
        help="a registered BabyAI gymnasium id, e.g. BabyAI-SynthSeq-v0 "
        "(= --set env.level=ID; default: the preset's)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="results folder (default results/train_babyai_<level>_<preset>)",
    )
    p.add_argument(
        "--per-tier",
        action="store_true",
        help="also evaluate each correction tier alone (= --set eval.per_tier=true)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="run seeds 0..N-1 into OUT/seed<s>/ and aggregate over seeds and tasks "
        "(OUT/results.md); default 1 = the single seed --seed into OUT",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a results folder of another configuration (its contents are moved "
        "to OUT/.replaced-<time>/)",
    )
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    return args


def main(argv=None) -> int:
    return run_cli(_main, argv)


def _main(argv) -> int:
    args = parse_args(argv)
    if args.preset not in BABYAI_PRESETS:
        raise UsageError(
            f"--preset {args.preset}: not a BabyAI preset; expected one of "
            f"{', '.join(p for p in BABYAI_PRESETS if p in PRESETS)}"
        )
    front = []
    if args.level is not None:
        front.append(f"env.level={args.level}")
    if args.per_tier:
        front.append("eval.per_tier=true")
    args.set = [*front, *args.set]
    seeds = [args.seed] if args.seeds == 1 else list(range(args.seeds))
    configs = {s: cli.config_from_args(args, seed=s) for s in seeds}
    if args.quiet:
        configs = {s: c.replace(train=c.train.replace(progress=False)) for s, c in configs.items()}
    level = configs[seeds[0]].env.level
    out = args.out or os.path.join("results", f"train_babyai_{level}_{args.preset}")
    echo = lambda s: print(s, flush=True)  # noqa: E731
    cli.claim_folder("experiments.train_babyai", configs, out, args.overwrite, echo)
    compile_cache.enable()

    from recapa_jax import pipeline

    if args.seeds == 1:
        result = pipeline.run_main_job(configs[seeds[0]], out, progress=not args.quiet, echo=echo)
        print(result.markdown)
        print(f"results in {out}/ ({result.wall_seconds:.0f} s)")
    else:
        pipeline.run_seeds(configs, out, progress=not args.quiet, echo=echo)
        with open(os.path.join(out, "results.md")) as f:
            print(f.read())
        print(f"results in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
