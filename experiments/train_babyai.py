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

from recapa_jax import cli, run_lock
from recapa_jax.config import PRESETS
from recapa_jax.errors import DEBUG_HELP, UsageError, run_cli

# every preset of the BabyAI suite (babyai, babyai_memory, babyai_10k, babyai_gpu, ...)
BABYAI_PRESETS = tuple(name for name, make in PRESETS.items() if make().suite == "babyai")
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
    cli.add_main_job_arguments(p, default_out="results/train_babyai_<level>_<preset>")
    args = p.parse_args(argv)
    cli.check_main_job_arguments(p, args)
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
    if args.level is not None:
        args.set = [f"env.level={args.level}", *args.set]
    cfg = cli.config_from_args(args)  # a bad value fails before the lock creates the folder
    out = args.out or os.path.join("results", f"train_babyai_{cfg.env.level}_{args.preset}")
    with run_lock.hold(out, echo=lambda s: print(s, flush=True)):
        return cli.run_main_jobs("experiments.train_babyai", args, out_of=lambda c: out)


if __name__ == "__main__":
    sys.exit(main())
