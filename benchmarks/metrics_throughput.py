"""Throughput and peak memory of the EPR / PAC metrics (NumPy, CPU) with the episode bootstrap.

    python -m benchmarks.metrics_throughput [--episodes 100000] [--length 200]
        [--resamples 1000] [--lags 10] [--estimators simple,matched] [--repeats 1]
        [--log STEPS.jsonl|.csv ...] [--quick] [--json OUT.json]

Arrays: two error levels (action: a two-state Markov chain with P(1->1) = 0.5,
P(0->1) = 0.02; subgoal: 0.4 / 0.01), episode lengths uniform in
[length/2, length], a per-step subgoal id (five equal segments), a task family
(6 values) and a horizon (1..5) per episode, so the matched estimator has real
cells to match in. Both levels are computed in one ``metrics_from_arrays`` call
(shared resamples), as ``python -m recapa_jax.metrics`` does.

For each estimator: the wall time of the whole call (validation, sufficient
statistics, point estimates, ``R`` bootstrap resamples, CIs, summaries), the
time without resamples (``point_s``) and their difference (``bootstrap_s``),
median over ``--repeats``; and the peak resident memory during the call above
the memory before it (``call_peak_mb``, RSS sampled every 5 ms with psutil) and
the process's peak RSS so far (``process_peak_mb``, ``resource.getrusage``). The
analytic EPR_1 = a - b of the action chain is printed next to the estimate.

``--log FILE`` (repeatable) also runs the command line ``python -m
recapa_jax.metrics FILE --json ... --quiet`` in a child process on a step log and
reports its wall time and peak RSS (``os.wait4`` on the child):
reading the log, building episodes, every metric with ``--resamples`` resamples.
NumPy only: no JAX import.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from recapa_jax.metrics import MetricsOptions, metrics_from_arrays, simulate_markov_errors

DEFAULT_JSON = os.path.join("results", "metrics_throughput.json")
CHAINS = {"action": (0.5, 0.02), "subgoal": (0.4, 0.01)}


def _maxrss_mb(who=resource.RUSAGE_SELF) -> float:
    """Peak RSS in MiB (``ru_maxrss`` is KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(who).ru_maxrss
    return r / (1 << 20) if sys.platform == "darwin" else r / 1024


class PeakRSS:
    """Peak resident memory of this process while the block runs, sampled by a thread."""

    def __init__(self, interval: float = 0.005):
        self.interval = interval
        self.base_mb = self.peak_mb = float("nan")

    def __enter__(self):
        try:
            import psutil
        except ImportError:  # psutil is a dev dependency; without it only the process peak
            self._proc = None
            return self
        self._proc = psutil.Process()
        self.base_mb = self.peak_mb = self._proc.memory_info().rss / (1 << 20)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(self.interval):
            self.peak_mb = max(self.peak_mb, self._proc.memory_info().rss / (1 << 20))

    def __exit__(self, *exc):
        if self._proc is not None:
            self._stop.set()
            self._thread.join()
            self.peak_mb = max(self.peak_mb, self._proc.memory_info().rss / (1 << 20))
        return False

    @property
    def above_base_mb(self) -> float:
        return self.peak_mb - self.base_mb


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
    opts = MetricsOptions(k=lags, estimator=estimator, seed=0, warn=False)

    def call(r):
        return metrics_from_arrays(
            data["errors"], data["lengths"], options=opts.replace(n_resamples=r), **ctx
        )

    totals, points, peaks = [], [], []
    res = None
    for _ in range(repeats):
        t = time.perf_counter()
        call(0)
        points.append(time.perf_counter() - t)
        with PeakRSS() as mem:
            t = time.perf_counter()
            res = call(resamples)
            totals.append(time.perf_counter() - t)
        peaks.append(mem.above_base_mb)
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
        "call_peak_mb": max(peaks),
        "process_peak_mb": _maxrss_mb(),
        "repeats": repeats,
        "n_cases": {lvl: res[lvl].n_cases for lvl in res.levels},
        "epr1_action": act.epr[1].value,
        "epr1_action_ci": list(act.epr[1].ci),
        "epr1_action_analytic": a - b,
    }


def run_log(path: str, resamples: int) -> dict:
    """The CLI on a step log in a child process: wall time and that child's peak RSS
    (from ``os.wait4``, which returns the resource usage of the one child)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "metrics.json")
        err_path = os.path.join(tmp, "stderr.txt")
        cmd = [sys.executable, "-m", "recapa_jax.metrics", path, "--json", out, "--quiet"]
        cmd += ["--resamples", str(resamples)]
        with open(err_path, "wb") as err:
            t = time.perf_counter()
            p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
            _, status, usage = os.wait4(p.pid, 0)
            wall = time.perf_counter() - t
        p.returncode = os.waitstatus_to_exitcode(status)
        with open(err_path, encoding="utf-8", errors="replace") as fh:
            stderr = fh.read()
        d = {}
        if p.returncode == 0:
            with open(out, encoding="utf-8") as fh:
                d = json.load(fh)
    peak = usage.ru_maxrss / (1 << 20) if sys.platform == "darwin" else usage.ru_maxrss / 1024
    rows = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 24):
            rows += chunk.count(b"\n")
    rows -= 1 if path.lower().endswith((".csv", ".tsv")) else 0
    return {
        "log": path,
        "rows": rows,
        "bytes": os.path.getsize(path),
        "resamples": resamples,
        "wall_s": wall,
        "peak_rss_mb": peak,
        "returncode": p.returncode,
        "stderr_tail": stderr.strip().splitlines()[-3:],
        "n_episodes": d.get("action", {}).get("n_episodes"),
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
    p.add_argument(
        "--log",
        action="append",
        default=[],
        metavar="FILE",
        help="also time the CLI on this step log (repeatable)",
    )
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
    for path in args.log:
        if not os.path.isfile(path):
            p.error(f"--log {path}: no such file")

    t = time.perf_counter()
    data = make_data(args.episodes, args.length, args.seed)
    sim_s = time.perf_counter() - t
    rows = [run_one(data, est, args.resamples, args.lags, args.repeats) for est in ests]
    del data
    logs = [run_log(path, args.resamples) for path in args.log]

    env = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "processor": platform.processor() or "unknown",
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    print(
        f"EPR/PAC metrics throughput: {args.episodes} episodes x {args.length} steps, "
        f"2 levels, lags 1..{args.lags}, {args.resamples} bootstrap resamples "
        f"(numpy {np.__version__}, {env['affinity'] or env['cpu_count']} CPUs; "
        f"simulation {sim_s:.1f} s, not counted)"
    )
    hdr = (
        f"{'estimator':<9} {'match_on':<26} {'total s':>8} {'point s':>8} {'boot s':>8} "
        f"{'resamples/s':>11} {'peak MB':>8}  EPR_1 action [CI] (analytic)"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        rps = f"{r['resamples_per_s']:.0f}" if r["resamples_per_s"] else "-"
        lo, hi = r["epr1_action_ci"]
        print(
            f"{r['estimator']:<9} {','.join(r['match_on']) or '-':<26} {r['total_s']:>8.2f} "
            f"{r['point_s']:>8.2f} {r['bootstrap_s']:>8.2f} {rps:>11} "
            f"{r['call_peak_mb']:>8.0f}  "
            f"{r['epr1_action']:.3f} [{lo:.3f}, {hi:.3f}] ({r['epr1_action_analytic']:.3f})"
        )
    print("(peak MB: resident memory above the level before the call, sampled every 5 ms)")
    if logs:
        print()
        print(f"{'CLI on a log':<40} {'rows':>11} {'MB on disk':>10} {'wall s':>8} {'peak MB':>8}")
        for r in logs:
            peak = f"{r['peak_rss_mb']:.0f}"
            status = "" if r["returncode"] == 0 else f"  exit {r['returncode']}: {r['stderr_tail']}"
            print(
                f"{os.path.basename(r['log']):<40} {r['rows']:>11,} {r['bytes'] / 2**20:>10.0f} "
                f"{r['wall_s']:>8.1f} {peak:>8}{status}"
            )
        print("(peak MB: the child process's peak resident memory)")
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
        "logs": logs,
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
