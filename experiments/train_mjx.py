"""The main job: demonstrations -> stage 1 -> stage 2 -> evaluation with and without the
three-tier correction -> results folder and summary table.

    python -m experiments.train_mjx                 # default CPU preset (minutes)
    python -m experiments.train_mjx --preset paper  # the paper's hyperparameters (GPU)
    python -m experiments.train_mjx --help

The run is :func:`recapa_jax.pipeline.run_main_job`; this script only parses arguments.
Outputs in ``--out`` (default ``results/train_mjx_<preset>``) are listed there.

The folder's identity is its ``manifest.json`` (every config section of every seed and
the package versions, :mod:`recapa_jax.manifest`): a rerun with an identical manifest
resumes (training from its latest intact checkpoint), a rerun with any other setting is
refused before anything is written (``--out`` elsewhere, or ``--overwrite``). A folder
another run is writing is refused (:mod:`recapa_jax.run_lock`). Errors are
one line (exit 2 for a bad option, 1 for a runtime fault; ``--debug`` for the traceback).

Several processes (hosts): set ``RECAPA_COORDINATOR=host:port``,
``RECAPA_NUM_PROCESSES`` and ``RECAPA_PROCESS_ID`` (or run under SLURM's ``srun``) and
start the same command in every process; training and the evaluation rollouts use
every process's devices and process 0 alone writes ``--out`` (README, "Several GPUs
and several hosts").
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

from recapa_jax import cli, compile_cache, pipeline, run_lock
from recapa_jax.errors import DEBUG_HELP, UsageError, run_cli
from recapa_jax.train.sharding import initialize_distributed


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.train_mjx",
        description="Train ReCAPA on MJX household demonstrations and evaluate it with the "
        "three-tier inference correction on and off.",
        epilog=DEBUG_HELP,
    )
    cli.add_experiment_arguments(p)
    cli.add_main_job_arguments(p, default_out="results/train_mjx_<preset>")
    args = p.parse_args(argv)
    cli.check_main_job_arguments(p, args)
    return args


def main(argv=None) -> int:
    return run_cli(_main, argv)


def _main(argv) -> int:
    args = parse_args(argv)
    initialize_distributed()  # before any JAX call: RECAPA_COORDINATOR/... or SLURM's
    primary = jax.process_index() == 0
    if jax.process_count() > 1 and args.seeds != 1:
        raise UsageError(f"--seeds {args.seeds}: a multi-process run takes one seed")
    cli.config_from_args(args)  # a bad value fails before the lock creates the folder
    out = args.out or os.path.join("results", f"train_mjx_{args.preset}")
    if not primary:
        return _follow(args, out)
    with run_lock.hold(out, echo=lambda s: print(s, flush=True)):
        return cli.run_main_jobs("experiments.train_mjx", args, out_of=lambda cfg: out)


def _follow(args, out) -> int:
    """Process k > 0 of a multi-process run: the same main job, writing and printing
    nothing (process 0 holds the lock, claims the folder and writes it)."""
    args.set = (["eval.per_tier=true"] if args.per_tier else []) + args.set
    cfg = cli.config_from_args(args)
    compile_cache.enable()
    cfg = cfg.replace(train=cfg.train.replace(progress=False))
    pipeline.run_main_job(cfg, out, progress=False, echo=lambda s: None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
