"""Command-line arguments shared by the experiment entry points: ``--preset``, ``--seed``
and repeatable ``--set section.field=value`` overrides of any config section; the other
options are shorthands for common overrides, applied before ``--set`` so that an explicit
``--set`` wins. The run's config is built and validated before any work starts."""

from __future__ import annotations

import argparse

from recapa_jax import compile_cache, pipeline
from recapa_jax.config import PRESETS, ConfigError, build_config
from recapa_jax.manifest import build_manifest, check_folder, write_manifest

# option dest -> (override key, help); inject_prob is a probability P, the others counts N
SHORTHANDS = {
    "demos": ("data.demos", "number of expert demonstrations"),
    "eval_episodes": ("eval.episodes", "evaluation tasks per run"),
    "min_horizon": ("env.min_horizon", "fewest subgoals per task"),
    "max_horizon": ("env.max_horizon", "most subgoals per task"),
    "num_objects": ("env.num_objects", "objects per scene"),
    "inject_prob": (
        "eval.inject_prob",
        "per-step probability of an injected wrong action during evaluation",
    ),
    "resamples": ("eval.resamples", "bootstrap resamples for CIs"),
}


def add_experiment_arguments(p: argparse.ArgumentParser, shorthands=tuple(SHORTHANDS)) -> None:
    """Add ``--preset``, ``--seed``, ``--set``, ``--correction`` and the shorthands."""
    p.add_argument(
        "--preset", default="default", choices=sorted(PRESETS), help="configuration preset"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of demos, training and evaluation")
    for dest in shorthands:
        key, text = SHORTHANDS[dest]
        typ, value = (float, "P") if dest == "inject_prob" else (int, "N")
        text = f"{text} (= --set {key}={value})"
        p.add_argument("--" + dest.replace("_", "-"), dest=dest, type=typ, default=None, help=text)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override any config field, e.g. --set train.stage2_steps=300 or "
        "--set correction.top_k=3 (repeatable; sections: model, loss, train, env, data, "
        "correction, eval, ppo)",
    )
    p.add_argument(
        "--correction",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="shorthand for --set correction.FIELD=VALUE (repeatable)",
    )


def overrides_from_args(args: argparse.Namespace) -> list[str]:
    """The shorthands, then ``--correction``, then ``--set`` (later items win)."""
    given = {key: getattr(args, dest, None) for dest, (key, _) in SHORTHANDS.items()}
    out = [f"{key}={v}" for key, v in given.items() if v is not None]
    for item in getattr(args, "correction", []):
        if "=" not in item:
            raise ConfigError(f"--correction expects FIELD=VALUE, got {item!r}")
        out.append(f"correction.{item}")
    return out + list(getattr(args, "set", []))


def config_from_args(args: argparse.Namespace, variant: str = "full", seed: int | None = None):
    """The run's validated config. Raises :class:`~recapa_jax.config.ConfigError`."""
    return build_config(
        args.preset,
        overrides_from_args(args),
        variant=variant,
        seed=args.seed if seed is None else seed,
    )


def claim_folder(entry_point: str, configs: dict, out: str, overwrite: bool, echo=print):
    """Check ``out`` against the run's manifest (:func:`recapa_jax.manifest.check_folder`)
    before any work, write the manifest and say what was decided. ``configs``: {seed:
    ExperimentConfig}. -> the FolderState."""
    doc = {str(s): c.to_dict() for s, c in configs.items()}
    manifest = build_manifest(entry_point, doc)
    state = check_folder(out, manifest, overwrite=overwrite)
    write_manifest(out, manifest)
    echo(state.describe())
    return state


def add_main_job_arguments(p: argparse.ArgumentParser, default_out: str) -> None:
    """The main jobs' own options: ``--out``, ``--per-tier``, ``--seeds``, ``--quiet``,
    ``--overwrite`` (check them with :func:`check_main_job_arguments`)."""
    p.add_argument("--out", default=None, help=f"results folder (default {default_out})")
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


def check_main_job_arguments(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")


def run_main_jobs(entry_point: str, args: argparse.Namespace, out_of, front=()) -> int:
    """Build every seed's config (``front`` overrides first), claim the results folder
    (``--out`` or ``out_of(first config)``), run the main job for one seed or
    :func:`recapa_jax.pipeline.run_seeds` for ``--seeds N``; print the table."""
    front = list(front) + (["eval.per_tier=true"] if args.per_tier else [])
    args.set = [*front, *args.set]
    seeds = [args.seed] if args.seeds == 1 else list(range(args.seeds))
    configs = {s: config_from_args(args, seed=s) for s in seeds}
    if args.quiet:
        configs = {s: c.replace(train=c.train.replace(progress=False)) for s, c in configs.items()}
    out = args.out or out_of(configs[seeds[0]])
    echo = lambda s: print(s, flush=True)
    claim_folder(entry_point, configs, out, args.overwrite, echo)
    compile_cache.enable()

    if args.seeds == 1:
        result = pipeline.run_main_job(configs[seeds[0]], out, progress=not args.quiet, echo=echo)
        print(result.markdown)
        print(f"results in {out}/ ({result.payload['wall_seconds']:.0f} s)")
    else:
        _, text = pipeline.run_seeds(configs, out, progress=not args.quiet, echo=echo)
        print(text)
        print(f"results in {out}/")
    return 0
