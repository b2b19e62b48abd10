"""Command-line arguments shared by the experiment entry points.

Every experiment takes ``--preset``, ``--seed`` and repeatable ``--set
section.field=value`` overrides of any config section (model, loss, train, env, data,
correction, eval, ppo); the other options are shorthands for common overrides (e.g.
``--demos 640`` = ``--set data.demos=640``) and are applied before ``--set``, so an
explicit ``--set`` wins. :func:`config_from_args` builds and validates the run's config
(:func:`recapa_jax.config.build_config`) before any work starts; a bad value is one
``error:`` line and exit code 2.
"""

from __future__ import annotations

import argparse
import sys

from recapa_jax.config import PRESETS, ConfigError, build_config

# option dest -> (override key, help)
SHORTHANDS = {
    "demos": ("data.demos", "number of expert demonstrations (= --set data.demos=N)"),
    "eval_episodes": ("eval.episodes", "evaluation tasks per run (= --set eval.episodes=N)"),
    "min_horizon": ("env.min_horizon", "fewest subgoals per task (= --set env.min_horizon=N)"),
    "max_horizon": ("env.max_horizon", "most subgoals per task (= --set env.max_horizon=N)"),
    "num_objects": ("env.num_objects", "objects per scene (= --set env.num_objects=N)"),
    "inject_prob": (
        "eval.inject_prob",
        "per-step probability of an injected wrong action during evaluation "
        "(= --set eval.inject_prob=P)",
    ),
    "resamples": ("eval.resamples", "bootstrap resamples for CIs (= --set eval.resamples=N)"),
}


def add_experiment_arguments(p: argparse.ArgumentParser, shorthands=tuple(SHORTHANDS)) -> None:
    """Add ``--preset``, ``--seed``, ``--set``, ``--correction`` and the shorthands."""
    p.add_argument(
        "--preset", default="default", choices=sorted(PRESETS), help="configuration preset"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of demos, training and evaluation")
    for dest in shorthands:
        key, text = SHORTHANDS[dest]
        typ = float if dest == "inject_prob" else int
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
    out = []
    for dest, (key, _) in SHORTHANDS.items():
        v = getattr(args, dest, None)
        if v is not None:
            out.append(f"{key}={v}")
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
    """Check ``out`` against the run's manifest before any work and write the manifest:
    a fresh folder starts, an identical one resumes (said so), another configuration's is
    refused (:class:`~recapa_jax.errors.ManifestMismatchError`, one line with the two ways
    on) unless ``overwrite``. ``configs``: {seed: ExperimentConfig}. -> the FolderState."""
    from recapa_jax.manifest import build_manifest, check_folder, write_manifest

    doc = {str(s): c.to_dict() for s, c in configs.items()}
    manifest = build_manifest(entry_point, doc)
    state = check_folder(out, manifest, overwrite=overwrite)
    write_manifest(out, manifest)
    echo(state.describe())
    return state


def fail(message: str, code: int = 2):
    """Print ``error: message`` on stderr and exit (2 = usage error, 1 = runtime fault)."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)
