"""Does the trajectory tier's score rank candidate actions? A probe of a finished
``experiments.train_mjx`` run (its checkpoint is loaded, nothing is trained).

    python -m experiments.probe_trajectory_tier                      # results/train_mjx_default
    python -m experiments.probe_trajectory_tier --run DIR --anchors 512 --json OUT.json

On held-out expert steps of the run (the main job's held-out split), see
:func:`recapa_jax.probes.trajectory_tier_probe` for what is measured.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.probe_trajectory_tier",
        description="Measure whether the trajectory tier's Sinkhorn score ranks the "
        "candidate actions of held-out expert steps (a finished train_mjx run).",
    )
    p.add_argument(
        "--run",
        default=os.path.join("results", "train_mjx_default"),
        help="results folder of experiments.train_mjx (with checkpoints/)",
    )
    p.add_argument("--anchors", type=int, default=512, help="held-out steps to probe")
    p.add_argument(
        "--json",
        default=None,
        help="write the result here (default RUN/probe_trajectory_tier.json)",
    )
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.anchors < 1:
        print(f"error: --anchors must be >= 1, got {args.anchors}", file=sys.stderr)
        return 2
    if not os.path.exists(os.path.join(args.run, "config.json")):
        print(
            f"error: {os.path.join(args.run, 'config.json')} not found: run "
            "python -m experiments.train_mjx first",
            file=sys.stderr,
        )
        return 2
    from recapa_jax.pipeline import load_run
    from recapa_jax.probes import trajectory_tier_probe
    from recapa_jax.reporting import files

    run = load_run(args.run)
    out = trajectory_tier_probe(
        run.params,
        run.model,
        run.held_out_episodes,
        run.config.correction,
        args.anchors,
        seed=run.config.seed,
    )
    text = json.dumps(out, indent=2)
    print(text)
    files.write_text(args.json or os.path.join(args.run, "probe_trajectory_tier.json"), text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
