"""Throughput of the EPR / PAC metrics (NumPy, CPU) with the episode bootstrap.

    python -m benchmarks.metrics_throughput [--episodes 100000] [--length 200]
        [--resamples 1000] [--lags 10] [--estimators simple,matched] [--repeats 1]
        [--quick] [--json OUT.json]

Data: two error levels (action: a two-state Markov chain with P(1->1) = 0.5,
P(0->1) = 0.02; subgoal: 0.4 / 0.01), episode lengths uniform in
[length/2, length], a per-step subgoal id (five equal segments), a task family
(6 values) and a horizon (1..5) per episode, so the matched estimator has real
cells to match in. Both levels are computed in one call (shared resamples), as
``python -m recapa_jax.metrics`` does.

For each estimator: the wall time of the whole call (validation, sufficient
statistics, point estimates, ``R`` bootstrap resamples, CIs, summaries), the
time without resamples (``point_s``) and their difference (``bootstrap_s``),
median over ``--repeats``. The analytic EPR_1 = a - b of the action chain is
printed next to the estimate as a sanity check. NumPy only: no JAX import.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

from recapa_jax.metrics import metrics_from_arrays, simulate_markov_errors

DEFAULT_JSON = os.path.join("results", "metrics_throughput.json")
CHAINS = {"action": (0.5, 0.02), "subgoal": (0.4, 0.01)}


def make_data(n_episodes: int, length: int, seed: int = 0) -> dict:
    """Synthetic logs: errors per level ``[E, T]``, lengths ``[E]`` and context."""
    rng = np.random.default_rng(seed)
    L = rng.integers(max(1, length // 2), length + 1, n_episodes)
    errors = {}
    for i, (lvl, (a, b)) in enumerate(CHAINS.items()):
        errors[lvl], _ = simulate_markov_errors(
            n_episodes, length, a, b, lengths=L, seed=seed + 1 + i
        )
    seg = max(1, length // 5)
    subgoal = np.minimum(np.arange(length) // seg, 4)[None, :].repeat(n_episodes, 0)
    return {
        "errors": errors,
        "lengths": L,
        "subgoal": subgoal,
        "category": rng.integers(0, 6, n_episodes),
        "horizon": rng.integers(1, 6, n_episodes),
    }


def run_one(data: dict, estimator: str, resamples: int, lags: int, repeats: int) -> dict:
    ctx = (
        {}
        if estimator == "simple"
        else {"subgoal": data["subgoal"], "category": data["category"], "horizon": data["horizon"]}
    )

    def call(r):
        return metrics_from_arrays(
            data["errors"],
            data["lengths"],
            k=lags,
            estimator=estimator,
            n_resamples=r,
            seed=0,
            warn=False,
            **ctx,
        )

    totals, points = [], []
    res = None
    for _ in range(repeats):
        t = time.perf_counter()
        call(0)
        points.append(time.perf_counter() - t)
        t = time.perf_counter()
        res = call(resamples)
        totals.append(time.perf_counter() - t)
    total = statistics.median(totals)
    point = statistics.median(points)
    act = res["action"]
    a, b = CHAINS["action"]
    return {
        "estimator": estimator,
        "match_on": act.settings["match_on"],
        "ipcw_strata": act.settings["ipcw_strata"],
        "n_cells": act.settings.get("n_cells"),
        "n_strata": act.settings.get("n_strata"),
        "total_s": total,
        "point_s": point,
        "bootstrap_s": max(total - point, 0.0),
        "resamples_per_s": resamples / max(total - point, 1e-9) if resamples else None,
        "repeats": repeats,
        "n_cases": {lvl: res[lvl].n_cases for lvl in res.levels},
        "epr1_action": act.epr[1].value,
        "epr1_action_ci": list(act.epr[1].ci),
        "epr1_action_analytic": a - b,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.metrics_throughput", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--episodes", type=int, default=100_000)
    p.add_argument("--length", type=int, default=200)
    p.add_argument("--resamples", type=int, default=1000)
    p.add_argument("--lags", type=int, default=10)
    p.add_argument("--estimators", default="simple,matched", help="comma list of simple, matched")
    p.add_argument("--repeats", type=int, default=1, help="timed repeats (median)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="10k episodes, 200 resamples")
    p.add_argument("--json", default=DEFAULT_JSON, help=f"output JSON (default {DEFAULT_JSON})")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.resamples = 10_000, 200
    ests = [s.strip() for s in args.estimators.split(",") if s.strip()]
    for s in ests:
        if s not in ("simple", "matched"):
            p.error(f"unknown estimator {s!r}; expected simple or matched")
    if args.episodes < 1 or args.length < 2 or args.resamples < 0 or args.repeats < 1:
        p.error("need --episodes >= 1, --length >= 2, --resamples >= 0, --repeats >= 1")

    t = time.perf_counter()
    data = make_data(args.episodes, args.length, args.seed)
    sim_s = time.perf_counter() - t
    rows = [run_one(data, est, args.resamples, args.lags, args.repeats) for est in ests]

    env = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "processor": platform.processor() or "unknown",
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    }
    print(
        f"EPR/PAC metrics throughput: {args.episodes} episodes x {args.length} steps, "
        f"2 levels, lags 1..{args.lags}, {args.resamples} bootstrap resamples "
        f"(numpy {np.__version__}, {env['affinity'] or env['cpu_count']} CPUs; "
        f"simulation {sim_s:.1f} s, not counted)"
    )
    hdr = (
        f"{'estimator':<9} {'match_on':<26} {'total s':>8} {'point s':>8} {'boot s':>8} "
        f"{'resamples/s':>11}  EPR_1 action [CI] (analytic)"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        rps = f"{r['resamples_per_s']:.0f}" if r["resamples_per_s"] else "-"
        lo, hi = r["epr1_action_ci"]
        print(
            f"{r['estimator']:<9} {','.join(r['match_on']) or '-':<26} {r['total_s']:>8.2f} "
            f"{r['point_s']:>8.2f} {r['bootstrap_s']:>8.2f} {rps:>11}  "
            f"{r['epr1_action']:.3f} [{lo:.3f}, {hi:.3f}] ({r['epr1_action_analytic']:.3f})"
        )
    out = {
        "benchmark": "metrics_throughput",
        "config": {
            "episodes": args.episodes,
            "length": args.length,
            "resamples": args.resamples,
            "lags": args.lags,
            "levels": list(CHAINS),
            "chains": {k: {"a": a, "b": b} for k, (a, b) in CHAINS.items()},
            "seed": args.seed,
        },
        "environment": env,
        "simulation_s": sim_s,
        "results": rows,
    }
    if args.json:
        d = os.path.dirname(args.json)
        if d:
            os.makedirs(d, exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=2)
            fh.write("\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
