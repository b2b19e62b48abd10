"""``python -m recapa_jax.metrics LOG [options]``: EPR / PAC tables, JSON and plots.

Errors are one line ``error: ...`` on stderr; the exit status is 2 for bad usage
(an unknown option, a bad value, options that contradict each other, or an option
that needs a column the log lacks) and 1 for a log or output path that cannot be
used (unreadable, malformed, without its required columns, not writable).
``--debug`` (or ``RECAPA_DEBUG=1``) shows the traceback instead. Output files are
written (atomically) before anything is printed, so ``... --json out.json | head``
keeps ``out.json``; a closed stdout ends the program quietly (exit status 141).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

from ..options import MetricsOptions, OptionError, parse_lags
from ..reporting.compare import compare
from ..reporting.groups import group_metrics
from ..reporting.robustness import matching_robustness
from .episodes import DEFAULT_COLUMNS, read_log
from .files import atomic_write_text, check_writable
from .tables import metrics_from_steps

__all__ = ["build_parser", "main"]

MAX_RESAMPLES = 100_000
EXIT_USAGE = 2
EXIT_FAULT = 1
EXIT_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a tool killed by a closed pipe

_EPILOG = """\
examples:
  python -m recapa_jax.metrics rollouts.jsonl
  python -m recapa_jax.metrics ours.csv --k 1..10 --json out.json --plot curves.png \\
      --compare baseline.csv
  python -m recapa_jax.metrics log.jsonl --level subgoal --estimator matched --match-on subgoal
  python -m recapa_jax.metrics log.jsonl --group-by length --bins 20,40,60,80,100,120,140
  python -m recapa_jax.metrics log.csv --column episode=traj --column error_action=fail

PAC rule: PAC_k = q(k)/q(1), AUC-PAC_W and the PAC slope are reported only when at
least --pac-min-cases first-error cases (default 20) are observed at lag 1 and at
least --pac-min-errors of them (default 5) have an error right after the first
error (the count behind q(1)); otherwise they are "undefined" with the reason, as
EPR is under censoring. A defined PAC_k's CI is the percentile interval of
q*(k)/q*(1) over the same bootstrap resamples of episodes.

Lags, windows and the PAC slope range are capped at the longest episode minus one
step (longer lags are never observed); a warning says so.

JSON: {"action": LEVEL, "subgoal": LEVEL}; LEVEL holds "epr" and "pac_ratio" keyed by k
("1", "2", ...) as {"value", "ci": [lo, hi], "n"} (plus "reason" when the value is
null), "auc_epr"/"auc_pac" keyed by W, "pac_slope", "epr_slope", "settings" (see
recapa_jax/metrics/reporting/estimates.py). With --compare: {"models": {label: {...}},
"comparisons": [...]}; with --group-by: {"by", "groups"}.

exit status: 0 done; 1 the log or an output path cannot be used (unreadable,
malformed, without the episode / step / error columns, not writable); 2 bad usage
(unknown option, bad value, options that contradict each other, or an option that
needs a column the log lacks: --match-on, --ipcw-strata, --group-by, --cases injected,
--robustness). --debug or RECAPA_DEBUG=1 shows the traceback of an error.
"""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``error: ...``, exit status 2)."""

    def error(self, message):
        raise _Usage(message)


class _Usage(Exception):
    """A command-line usage error (exit status 2)."""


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


def _windows(text: str):
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a comma list of window sizes W (e.g. 3,5), got {text!r}"
        ) from None
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"window sizes must be integers >= 1, got {text!r}")
    return tuple(sorted(set(vals)))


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


def _int_at_least(lo: int, hi: int | None = None):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"expected an integer <= {hi}, got {v}")
        return v

    return parse


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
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
        help="lags: N (lags 1..N), A..B, or a comma list such as 1,2,5 (default 1..10)",
    )
    p.add_argument(
        "--windows",
        type=_windows,
        default=(3, 5),
        metavar="W[,W...]",
        help="windows W of AUC-EPR_W and AUC-PAC_W, a comma list: 3,5 (the default) "
        "reports W=3 and W=5, and 5 reports W=5 only",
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
        type=_int_at_least(1),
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
        type=_nonneg_float,
        default=1e-3,
        help="epsilon regularising q(1) and ln q (default 1e-3; 0 = off)",
    )
    p.add_argument(
        "--pac-min-cases",
        type=_int_at_least(0),
        default=20,
        metavar="N",
        help="PAC needs at least N first-error cases observed at lag 1 (default 20; "
        "0 with --pac-min-errors 0 = no rule)",
    )
    p.add_argument(
        "--pac-min-errors",
        type=_int_at_least(0),
        default=5,
        metavar="N",
        help="PAC needs at least N of them with an error at t0+1 (default 5)",
    )
    p.add_argument(
        "--resamples",
        type=_int_at_least(0, MAX_RESAMPLES),
        default=1000,
        help=f"bootstrap resamples (default 1000, at most {MAX_RESAMPLES:,})",
    )
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="bootstrap seed (default 0)")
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
    p.add_argument(
        "--debug",
        action="store_true",
        help="show the traceback of an error (also: environment RECAPA_DEBUG=1)",
    )
    return p


def _options(args) -> MetricsOptions:
    match_on = None
    if args.match_on is not None:
        match_on = () if args.match_on.strip().lower() in ("none", "") else args.match_on
    return MetricsOptions(
        k=args.k,
        windows=args.windows,
        estimator=args.estimator,
        match_on=match_on,
        exclude_own_episode=args.exclude_own_episode,
        time_bin_width=args.time_bin,
        horizon_bins=args.horizon_bins,
        ipcw=not args.no_ipcw,
        ipcw_strata=args.ipcw_strata or "auto",
        pac_range=args.pac_range,
        pac_eps=args.pac_eps,
        pac_min_cases=args.pac_min_cases,
        pac_min_errors=args.pac_min_errors,
        n_resamples=args.resamples,
        seed=args.seed,
        confidence=args.confidence,
    )


def _labels(paths, given) -> list[str]:
    if given and len(given) != len(paths):
        raise OptionError(f"{len(given)} --label values for {len(paths)} logs")
    if given:
        return list(given)
    names = [os.path.splitext(os.path.basename(p))[0] for p in paths]
    out = []
    for i, n in enumerate(names):
        out.append(n if names.count(n) == 1 else f"{n}#{i + 1}")
    return out


def _cap_lags(opts: MetricsOptions, longest: int) -> tuple[MetricsOptions, list[str]]:
    """Drop lags and windows that no episode is long enough to show."""
    cap = max(1, longest - 1)
    if opts.max_lag <= cap:
        return opts, []
    msgs = []
    ks = [k for k in opts.lags if k <= cap]
    if not ks:
        raise OptionError(
            f"--k {_span(opts.lags)}: no lag is shorter than the longest episode ({longest} "
            f"steps); ask for lags up to {cap}"
        )
    changes: dict = {}
    if len(ks) < len(opts.lags):
        changes["k"] = tuple(ks)
        msgs.append(
            f"--k {_span(opts.lags)} exceeds the longest episode ({longest} steps): "
            f"lags capped at {cap}"
        )
    wins = tuple(w for w in opts.windows if w <= cap)
    if wins != opts.windows:
        changes["windows"] = wins
        dropped = [w for w in opts.windows if w > cap]
        msgs.append(f"--windows {dropped} exceed the longest episode ({longest} steps): dropped")
    if opts.pac_range is not None and opts.pac_range[1] > cap:
        lo = min(opts.pac_range[0], max(1, cap - 1))
        hi = max(lo + 1, cap)
        changes["pac_range"] = (lo, hi)
        msgs.append(f"--pac-range {opts.pac_range[0]}..{opts.pac_range[1]} capped at {lo}..{hi}")
    return opts.replace(**changes), msgs


def _span(lags) -> str:
    lags = list(lags)
    if len(lags) > 2 and lags == list(range(lags[0], lags[-1] + 1)):
        return f"{lags[0]}..{lags[-1]}"
    return ",".join(map(str, lags)) if len(lags) <= 6 else f"{lags[0]}..{lags[-1]}"


def _robustness(table, levels, args, opts) -> dict:
    if args.no_context or not table.context:
        raise OptionError("--robustness needs context columns (subgoal_id, horizon, family)")
    ctx = {k: table.context[k] for k in ("subgoal", "horizon", "category") if k in table.context}
    base = opts.replace(warn=False)
    return {
        lvl: matching_robustness(table.errors[lvl], table.lengths, level=lvl, options=base, **ctx)
        for lvl in levels
    }


def _compute(args, opts, out: list) -> tuple:
    """Read the logs and compute, appending the printed tables to ``out``.

    Returns:
      ``(JSON payload, results for the plot, levels, warning messages)``.
    """
    levels = ("action", "subgoal") if args.level == "both" else (args.level,)
    columns = dict(args.column)
    paths = [args.log, *args.compare]
    labels = _labels(paths, args.label)
    if args.group_by and args.compare:
        raise OptionError("--group-by works on one log; drop --compare")
    if args.bins and not args.group_by:
        raise OptionError("--bins needs --group-by horizon or length")
    steps = {"cases": args.cases, "use_context": not args.no_context}
    messages: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tables = [
            read_log(
                p, columns=columns, levels=levels, format=args.format, step_base=args.step_base
            )
            for p in paths
        ]
        opts, capped = _cap_lags(opts, max(int(t.lengths.max()) for t in tables))
        messages.extend(capped)
        if args.group_by:
            by = "category" if args.group_by == "family" else args.group_by
            g = group_metrics(
                tables[0], by=by, bins=args.bins, levels=levels, options=opts, **steps
            )
            out.append(str(g))
            payload = g.to_dict()
            results = list(g.groups.values())
        else:
            results = [
                metrics_from_steps(
                    t, levels=levels, label=lab, options=opts.replace(seed=opts.seed + i), **steps
                )
                for i, (t, lab) in enumerate(zip(tables, labels, strict=True))
            ]
            comps = [compare(results[0], r) for r in results[1:]]
            robust = _robustness(tables[0], levels, args, opts) if args.robustness else {}
            out.append("\n\n".join(str(r) for r in results))
            out.extend(f"\n{c}" for c in comps)
            out.extend(f"\nlevel '{lvl}' ({labels[0]}): {rep}" for lvl, rep in robust.items())
            models = {r.label: r.to_dict() for r in results}
            for lvl, rep in robust.items():
                models[results[0].label][lvl]["robustness"] = rep.to_dict()
            if comps:
                payload = {"models": models, "comparisons": [c.to_dict() for c in comps]}
            else:
                payload = models[results[0].label]
    messages.extend(str(w.message) for w in caught)
    return payload, results, levels, messages


def run(args) -> int:
    """Run the CLI on parsed arguments (exceptions propagate; :func:`main` reports them)."""
    opts = _options(args)
    for path in (args.json, args.plot):
        if path:
            check_writable(path)
    printed: list[str] = []
    payload, results, levels, messages = _compute(args, opts, printed)
    for m in messages:
        print(f"warning: {m}", file=sys.stderr)
    if args.json:
        text = json.dumps(payload, indent=2, allow_nan=False) + "\n"
        atomic_write_text(args.json, text)
        printed.append(f"wrote {args.json}")
    if args.plot:
        from ..reporting.plotting import plot_curves

        plot_curves(results, args.plot, levels=levels)
        printed.append(f"wrote {args.plot}")
    if not args.quiet:
        print("\n".join(printed))
    sys.stdout.flush()
    return 0


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None:
        what = exc.strerror or exc.__class__.__name__
        text = f"{exc.filename}: {what}"
    else:
        text = str(exc) or exc.__class__.__name__
    return " ".join(text.split())


def main(argv=None) -> int:
    """Entry point; returns the exit status (0, 1 = fault, 2 = usage, 141 = closed stdout)."""
    debug = os.environ.get("RECAPA_DEBUG", "").strip() not in ("", "0")
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug or "--debug" in argv
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:  # --help / --version
            return int(exc.code or 0)
        return run(args)
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_PIPE
    except (_Usage, OptionError) as exc:
        if debug:
            raise
        _report(f"error: {_one_line(exc)}")
        return EXIT_USAGE
    except (OSError, ValueError, MemoryError, ImportError) as exc:
        if debug:
            raise
        prefix = "out of memory: " if isinstance(exc, MemoryError) else ""
        _report(f"error: {prefix}{_one_line(exc)}")
        return EXIT_FAULT
    except KeyboardInterrupt:
        _report("error: interrupted")
        return 130


def _report(line: str) -> None:
    try:
        print(line, file=sys.stderr)
    except (BrokenPipeError, OSError):
        pass


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush does not fail
    (the recipe of the Python documentation on SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass
