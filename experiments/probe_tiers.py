"""Do the correction tiers' scores rank what they are asked to rank? A probe of a finished
``experiments.train_mjx`` run (its checkpoint is loaded, nothing is trained).

    python -m experiments.probe_tiers                      # results/train_mjx_default
    python -m experiments.probe_tiers --run DIR --json OUT.json

On the run's held-out expert episodes, with the run's correction numbers as configured
(``--calibrated`` uses the fitted ones from its config.json): the prompt tokens' spread,
own vs mismatched prompt, each tier's agreement with the expert, the paper rules'
overrides; see :func:`recapa_jax.probes.tier_probe` and
:func:`recapa_jax.probes.trajectory_tier_probe`. Per task family
(:func:`recapa_jax.probes.family_breakdown`): the offline accuracies on the held-out
episodes and, from the run's clean ``logs_correction_off.npz``, the success rate and
where the first action error happens (a family's blind spot). By position in the
episode and in the subgoal (:func:`recapa_jax.probes.position_breakdown`): the policy's
and each score's agreement with the expert at the first step vs later steps; from the
same logs, the step of the failed episodes' first wrong action
(:func:`recapa_jax.probes.first_error_steps`), how confident it was and where the oracle's
action ranked among the candidates; with the ``slip`` regime's logs, the same after the
slip (``slip_first_errors``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import numpy as np

from recapa_jax import files, suites
from recapa_jax.errors import UsageError, run_cli
from recapa_jax.inference import CorrectionConfig
from recapa_jax.pipeline import load_run
from recapa_jax.probes import family_breakdown, first_error_steps, tier_probe, trajectory_tier_probe


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.probe_tiers",
        description="Measure each correction tier's score on the held-out expert steps of a "
        "finished train_mjx run.",
    )
    p.add_argument(
        "--run",
        default=os.path.join("results", "train_mjx_default"),
        help="results folder of experiments.train_mjx (with checkpoints/)",
    )
    p.add_argument("--anchors", type=int, default=512, help="held-out steps for the ranking probe")
    p.add_argument(
        "--calibrated",
        action="store_true",
        help="use the run's calibrated correction numbers (default: as configured)",
    )
    p.add_argument(
        "--json", default=None, help="write the result here (default RUN/probe_tiers.json)"
    )
    return p.parse_args(argv)


def main(argv=None) -> int:
    return run_cli(_main, argv)


def _main(argv) -> int:
    args = parse_args(argv)
    if args.anchors < 1:
        raise UsageError(f"--anchors must be >= 1, got {args.anchors}")
    cfg_path = os.path.join(args.run, "config.json")
    if not os.path.exists(cfg_path):
        raise UsageError(f"{cfg_path} not found: run python -m experiments.train_mjx first")
    run = load_run(args.run)
    cc = run.config.correction
    if args.calibrated:
        with open(cfg_path) as f:
            fitted = json.load(f).get("calibrated_correction", {}).get("main")
        if fitted is None:
            raise UsageError(f"{cfg_path} holds no calibrated correction")
        names = {f.name for f in dataclasses.fields(CorrectionConfig)}
        cc = CorrectionConfig(**{k: v for k, v in fitted.items() if k in names})
    out = {
        "tiers": tier_probe(run.params, run.model, run.held_out_episodes, cc, run.config.seed),
        "trajectory_ranking": trajectory_tier_probe(
            run.params, run.model, run.held_out_episodes, cc, args.anchors, run.config.seed
        ),
    }
    suite = suites.get(run.config.suite)
    gates = {"action": cc.action_gate, "trajectory": cc.trajectory_gate}
    logs = _logs(args.run, "logs_correction_off.npz")
    if logs is not None and "decision_ok" in logs.extras:
        out["rollout_first_errors"] = first_error_steps(logs, gates)
    slip_logs = _logs(args.run, "logs_slip__correction_off.npz")
    if slip_logs is not None and "decision_ok" in slip_logs.extras:
        out["slip_first_errors"] = first_error_steps(slip_logs, gates, after_slip=True)
    out["families"] = family_breakdown(
        run.params,
        run.model,
        run.held_out_episodes,
        logs,
        episode_family=suite.episode_family,
        names=suite.FAMILY_NAMES,
    )
    text = json.dumps(out, indent=2)
    print(text)
    files.write_text(args.json or os.path.join(args.run, "probe_tiers.json"), text + "\n")
    return 0


def _logs(run_dir: str, name: str):
    """The run's rollout logs ``name`` (the fields the probes read), or None when the run
    has none."""
    path = os.path.join(run_dir, name)
    if not os.path.exists(path):
        return None
    with np.load(path) as z:
        fields = ("family", "success", "error_action", "valid", "subgoal", "injected")
        extras = {k[len("extras.") :]: z[k] for k in z.files if k.startswith("extras.")}
        return argparse.Namespace(**{k: z[k] for k in fields}, extras=extras)


if __name__ == "__main__":
    raise SystemExit(main())
