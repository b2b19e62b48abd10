"""The main job: demonstrations -> stage 1 -> stage 2 -> evaluation with and without the
three-tier correction -> results folder and summary table.

    python -m experiments.train_mjx                 # default CPU preset (minutes)
    python -m experiments.train_mjx --preset paper  # the paper's hyperparameters (GPU)
    python -m experiments.train_mjx --help

The run is :func:`recapa_jax.pipeline.run_main_job`; this script only parses arguments.
Outputs in ``--out`` (default ``results/train_mjx_<preset>``) are listed there.
"""

from __future__ import annotations

import argparse
import os
import sys

from recapa_jax import cli, compile_cache


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.train_mjx",
        description="Train ReCAPA on MJX household demonstrations and evaluate it with the "
        "three-tier inference correction on and off.",
    )
    cli.add_experiment_arguments(p)
    p.add_argument(
        "--out", default=None, help="results folder (default results/train_mjx_<preset>)"
    )
    p.add_argument(
        "--per-tier",
        action="store_true",
        help="also evaluate each correction tier alone (= --set eval.per_tier=true)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.per_tier:
        args.set = ["eval.per_tier=true", *args.set]
    try:
        cfg = cli.config_from_args(args)
    except ValueError as e:
        cli.fail(str(e))
    if args.quiet:
        cfg = cfg.replace(train=cfg.train.replace(progress=False))
    out = args.out or os.path.join("results", f"train_mjx_{args.preset}")
    compile_cache.enable()

    from recapa_jax.pipeline import run_main_job

    result = run_main_job(cfg, out, progress=not args.quiet, echo=lambda s: print(s, flush=True))
    print(result.markdown)
    print(f"results in {out}/ ({result.wall_seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
