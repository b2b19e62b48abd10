"""``python -m recapa_jax.metrics LOG [options]``: EPR / PAC tables, JSON and plots."""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

from .analysis import compare, group_metrics, matching_robustness
from .api import parse_lags
from .logs import DEFAULT_COLUMNS, read_log
from .plotting import plot_curves
from .tables import metrics_from_steps

__all__ = ["build_parser", "main"]

_EPILOG = """\
examples:
  python -m recapa_jax.metrics rollouts.jsonl
  python -m recapa_jax.metrics ours.csv --k 1..10 --json out.json --plot curves.png \\
      --compare baseline.csv
  python -m recapa_jax.metrics log.jsonl --level subgoal --estimator matched --match-on subgoal
  python -m recapa_jax.metrics log.jsonl --group-by length --bins 20,40,60,80,100,120,140
  python -m recapa_jax.metrics log.csv --column episode=traj --column error_action=fail

JSON: {"action": LEVEL, "subgoal": LEVEL}; LEVEL holds "epr" and "pac_ratio" keyed by k
("1", "2", ...) as {"value", "ci": [lo, hi], "n"}, "auc_epr"/"auc_pac" keyed by W,
"pac_slope", "epr_slope", "settings" (see recapa_jax/metrics/results.py). With --compare:
{"models": {label: {...}}, "comparisons": [...]}; with --group-by: {"by", "groups"}.
"""


def _column(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected LOGICAL=NAME, got {text!r}")
    k, v = text.split("=", 1)
    k = k.strip()
    if k not in DEFAULT_COLUMNS:
        raise argparse.ArgumentTypeError(
            f"unknown logical column {k!r}; expected one of {', '.join(DEFAULT_COLUMNS)}"
        )
    v = v.strip()
    return k, (None if v.lower() in ("", "none", "-") else v)


def _lags(text: str):
    try:
        return parse_lags(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _pair(text: str):
    lags = _lags(text)
    if len(lags) < 2:
        raise argparse.ArgumentTypeError(f"need a range of at least two lags, got {text!r}")
    return (lags[0], lags[-1])


def _floats(text: str):
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def _prob(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a value in (0, 1), got {v}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m recapa_jax.metrics",
        description=(
            "Error Propagation Rate (EPR) and Propagation Attenuation Coefficient (PAC) of "
            "step-level error logs (JSONL or CSV, one row per step), with bootstrap CIs."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("log", metavar="LOG", help="step log (.jsonl or .csv)")
    p.add_argument(
        "--level",
        choices=("action", "subgoal", "both"),
        default="both",
        help="error level(s) to report (default: both)",
    )
    p.add_argument(
        "--k",
        type=_lags,
        default=parse_lags(10),
        metavar="LAGS",
        help="lags: N (1..N), A..B or a comma list (default 1..10)",
    )
    p.add_argument(
        "--windows",
        type=_lags,
        default=(3, 5),
        metavar="W",
        help="AUC windows, comma list (default 3,5)",
    )
    p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="draw EPR-vs-k and PAC-vs-k with CI bands")
    p.add_argument(
        "--compare",
        metavar="OTHER_LOG",
        action="append",
        default=[],
        help="another model's log (repeatable): overlaid in the plot and compared "
        "with LOG (difference and relative reduction with CIs)",
    )
    p.add_argument(
        "--label",
        action="append",
        default=[],
        help="model names, in order LOG, OTHER_LOG... (default: file names)",
    )
    p.add_argument(
        "--estimator",
        choices=("auto", "simple", "matched"),
        default="auto",
        help="simple (main text) or matched case-control (Appendix E); auto = matched "
        "when the log has subgoal/horizon/family columns",
    )
    p.add_argument(
        "--match-on",
        metavar="KEYS",
        help="matching keys, comma list of subgoal,horizon,category,time "
        "(default: every context column present); 'none' = no matching",
    )
    p.add_argument(
        "--exclude-own-episode",
        action="store_true",
        help="matched controls from other episodes only",
    )
    p.add_argument(
        "--time-bin",
        type=int,
        default=10,
        metavar="STEPS",
        help="bin width of the 'time' matching key (default 10)",
    )
    p.add_argument(
        "--horizon-bins",
        type=_floats,
        metavar="EDGES",
        help="bin edges for the horizon context, comma list",
    )
    p.add_argument(
        "--no-ipcw",
        action="store_true",
        help="complete-case analysis instead of inverse-probability-of-censoring weighting",
    )
    p.add_argument(
        "--ipcw-strata",
        metavar="KEYS",
        help="IPCW strata, comma list of t0,subgoal,horizon,category (default: t0 "
        "plus category and horizon when present)",
    )
    p.add_argument(
        "--pac-range",
        type=_pair,
        metavar="A..B",
        help="lags of the PAC slope fit (default 1..max k)",
    )
    p.add_argument(
        "--pac-eps",
        type=float,
        default=1e-3,
        help="epsilon regularising q(1) and ln q (default 1e-3; 0 = off)",
    )
    p.add_argument(
        "--resamples", type=_nonneg_int, default=1000, help="bootstrap resamples (default 1000)"
    )
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--confidence", type=_prob, default=0.95, help="CI level (default 0.95)")
    p.add_argument(
        "--cases",
        choices=("first_error", "injected"),
        default="first_error",
        help="case times: first error (default) or first injected error",
    )
    p.add_argument(
        "--no-context", action="store_true", help="ignore subgoal/horizon/family columns"
    )
    p.add_argument(
        "--group-by",
        choices=("family", "category", "horizon", "length"),
        help="report per task family, horizon or task length (Table 6)",
    )
    p.add_argument(
        "--bins",
        type=_floats,
        metavar="EDGES",
        help="bin edges for --group-by horizon/length, comma list",
    )
    p.add_argument(
        "--column",
        type=_column,
        action="append",
        default=[],
        metavar="LOGICAL=NAME",
        help="column names: "
        + ", ".join(f"{k} (default '{v}')" for k, v in DEFAULT_COLUMNS.items()),
    )
    p.add_argument(
        "--format", choices=("jsonl", "csv", "tsv"), help="log format (default: from the extension)"
    )
    p.add_argument(
        "--step-base",
        type=int,
        help="first step of each episode (default: the smallest step in the log)",
    )
    p.add_argument(
        "--robustness",
        action="store_true",
        help="also run the matched estimator under several matching choices (none, "
        "each key, all keys, + time, other episodes only) and report the spread",
    )
    p.add_argument("--quiet", action="store_true", help="do not print the tables")
    return p


def _options(args) -> dict:
    match_on = None
    if args.match_on is not None:
        match_on = () if args.match_on.strip().lower() in ("none", "") else args.match_on
    opts = {
        "k": args.k,
        "windows": args.windows,
        "estimator": args.estimator,
        "match_on": match_on,
        "exclude_own_episode": args.exclude_own_episode,
        "time_bin_width": args.time_bin,
        "horizon_bins": args.horizon_bins,
        "ipcw": not args.no_ipcw,
        "pac_range": args.pac_range,
        "pac_eps": args.pac_eps,
        "n_resamples": args.resamples,
        "confidence": args.confidence,
        "cases": args.cases,
        "use_context": not args.no_context,
    }
    if args.ipcw_strata:
        opts["ipcw_strata"] = args.ipcw_strata
    return opts


def _labels(paths, given) -> list[str]:
    if given and len(given) != len(paths):
        raise ValueError(f"{len(given)} --label values for {len(paths)} logs")
    if given:
        return list(given)
    names = [os.path.splitext(os.path.basename(p))[0] for p in paths]
    out = []
    for i, n in enumerate(names):
        out.append(n if names.count(n) == 1 else f"{n}#{i + 1}")
    return out


def _robustness(table, levels, args, opts) -> dict:
    if args.no_context or not table.context:
        raise ValueError("--robustness needs context columns (subgoal_id, horizon, family)")
    keep = (
        "k",
        "windows",
        "ipcw",
        "pac_range",
        "pac_eps",
        "n_resamples",
        "confidence",
        "time_bin_width",
        "horizon_bins",
    )
    kw = {k: opts[k] for k in keep}
    if "ipcw_strata" in opts:
        kw["ipcw_strata"] = opts["ipcw_strata"]
    ctx = {k: table.context[k] for k in ("subgoal", "horizon", "category") if k in table.context}
    return {
        lvl: matching_robustness(
            table.errors[lvl], table.lengths, level=lvl, seed=args.seed, warn=False, **ctx, **kw
        )
        for lvl in levels
    }


def run(args) -> int:
    levels = ("action", "subgoal") if args.level == "both" else (args.level,)
    columns = dict(args.column)
    paths = [args.log, *args.compare]
    labels = _labels(paths, args.label)
    opts = _options(args)
    out_json = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tables = [
            read_log(
                p, columns=columns, levels=levels, format=args.format, step_base=args.step_base
            )
            for p in paths
        ]
        if args.group_by:
            if args.compare:
                raise ValueError("--group-by works on one log; drop --compare")
            by = "category" if args.group_by == "family" else args.group_by
            g = group_metrics(
                tables[0], by=by, bins=args.bins, levels=levels, seed=args.seed, **opts
            )
            if not args.quiet:
                print(g)
            out_json = g.to_dict()
            results = [r for r in g.groups.values()]
        else:
            if args.bins:
                raise ValueError("--bins needs --group-by horizon or length")
            results = [
                metrics_from_steps(t, levels=levels, label=lab, seed=args.seed + i, **opts)
                for i, (t, lab) in enumerate(zip(tables, labels, strict=True))
            ]
            comps = [compare(results[0], r) for r in results[1:]]
            robust = {}
            if args.robustness:
                robust = _robustness(tables[0], levels, args, opts)
            if not args.quiet:
                print("\n\n".join(str(r) for r in results))
                for c in comps:
                    print()
                    print(c)
                for lvl, rep in robust.items():
                    print(f"\nlevel '{lvl}' ({labels[0]}): {rep}")
            models = {r.label: r.to_dict() for r in results}
            for lvl, rep in robust.items():
                models[results[0].label][lvl]["robustness"] = rep.to_dict()
            if comps:
                out_json = {"models": models, "comparisons": [c.to_dict() for c in comps]}
            else:
                out_json = models[results[0].label]
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    if args.json:
        d = os.path.dirname(args.json)
        if d:
            os.makedirs(d, exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out_json, fh, indent=2, allow_nan=False)
            fh.write("\n")
        if not args.quiet:
            print(f"wrote {args.json}")
    if args.plot:
        plot_curves(results, args.plot, levels=levels)
        if not args.quiet:
            print(f"wrote {args.plot}")
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
