"""``python -m recapa_jax.metrics LOG [options]``: EPR / PAC tables, JSON and plots.

Runs under :func:`recapa_jax.errors.run_cli` (one-line errors; the exit statuses are in
``--help``). Output files are written (atomically) before anything is printed, so ``...
--json out.json | head`` keeps ``out.json``. The estimation flags are
:class:`~recapa_jax.metrics.MetricsOptions` fields (:data:`OPTION_FLAGS`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import warnings

from ...errors import RunError, UsageError, run_cli
from ...files import check_writable, write_text
from ..options import ESTIMATORS, INT_FIELDS, MetricsOptions, OptionError, parse_windows
from ..reporting.compare import compare
from ..reporting.curves import plot_curves
from ..reporting.groups import group_metrics
from ..reporting.robustness import matching_robustness
from .episodes import DEFAULT_COLUMNS, read_log
from .tables import CASES, _context_kwargs, metrics_from_steps

__all__ = ["OPTION_FLAGS", "build_parser", "main"]

MAX_RESAMPLES = 100_000

_EPILOG = """\
examples:
  python -m recapa_jax.metrics rollouts.jsonl
  python -m recapa_jax.metrics ours.csv --k 1..10 --json out.json --plot curves.png \\
      --compare baseline.csv
  python -m recapa_jax.metrics log.jsonl --level subgoal --estimator matched --match-on subgoal
  python -m recapa_jax.metrics log.jsonl --group-by length --bins 20,40,60,80,100,120,140
  python -m recapa_jax.metrics log.csv --column episode=traj --column error_action=fail

PAC rule: PAC_k = q(k)/q(1), AUC-PAC_W and the PAC slope are reported only when at
least --pac-min-cases first-error cases are observed at lag 1 and at least
--pac-min-errors of them have an error right after the first error (the count behind
q(1)); otherwise they are "undefined" with the reason, as EPR is under censoring. A
defined PAC_k's CI is the percentile interval of q*(k)/q*(1) over the same bootstrap
resamples of episodes.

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


def _column(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected LOGICAL=NAME, got {text!r}")
    k, v = (x.strip() for x in text.split("=", 1))
    if k not in DEFAULT_COLUMNS:
        raise argparse.ArgumentTypeError(
            f"unknown logical column {k!r}; expected one of {', '.join(DEFAULT_COLUMNS)}"
        )
    return k, (None if v.lower() in ("", "none", "-") else v)


def _arg(parse, expected: str):
    """An argparse type: ``parse(text)``; a ValueError reads "expected <expected>, got 'text'"."""

    def typed(text: str):
        try:
            return parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None

    return typed


_floats = _arg(lambda t: [float(x) for x in t.split(",") if x.strip()], "comma-separated numbers")
_windows = _arg(parse_windows, "a comma list of window sizes W >= 1 (e.g. 3,5)")


def _int_at_least(lo: int, hi: int | None = None):
    def parse(text: str) -> int:
        v = _arg(int, "an integer")(text)
        if v < lo or (hi is not None and v > hi):
            bound = f">= {lo}" if v < lo else f"<= {hi}"
            raise argparse.ArgumentTypeError(f"expected an integer {bound}, got {v}")
        return v

    return parse


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, ``error: ...``, exit status 2 (via run_cli)
        raise UsageError(message)


# MetricsOptions field -> its flag's help. The flag is the field's name (``--pac-min-cases``;
# ``--no-X`` for a field that defaults to True) unless renamed in _FLAG_NAMES; the default
# (%(default)s in the help) and the validation are the dataclass's; the type follows the
# default's (bool: a switch, int: an integer >= the field's minimum) unless _KWARGS gives one.
OPTION_FLAGS = {
    "k": "lags: N (lags 1..N), A..B, or a comma list such as 1,2,5 (default 1..%(default)s)",
    "windows": "windows W of AUC-EPR_W and AUC-PAC_W, a comma list: 3,5 (the default) "
    "reports W=3 and W=5, and 5 reports W=5 only",
    "estimator": "simple (main text) or matched case-control (Appendix E); auto = "
    "matched when the log has subgoal/horizon/family columns",
    "match_on": "matching keys, comma list of subgoal,horizon,category,time (default: "
    "every context column present); 'none' = no matching",
    "exclude_own_episode": "matched controls from other episodes only",
    "time_bin_width": "bin width of the 'time' matching key (default %(default)s)",
    "horizon_bins": "bin edges for the horizon context, comma list",
    "ipcw": "complete-case analysis instead of inverse-probability-of-censoring weighting",
    "ipcw_strata": "IPCW strata, comma list of t0,subgoal,horizon,category (default: t0 "
    "plus category and horizon when present)",
    "pac_range": "lags of the PAC slope fit (default 1..max k)",
    "pac_eps": "epsilon regularising q(1) and ln q (default %(default)s; 0 = off)",
    "pac_min_cases": "PAC needs at least N first-error cases observed at lag 1 (default "
    "%(default)s; 0 with --pac-min-errors 0 = no rule)",
    "pac_min_errors": "PAC needs at least N of them with an error at t0+1 (default %(default)s)",
    "n_resamples": f"bootstrap resamples (default %(default)s, at most {MAX_RESAMPLES:,})",
    "seed": "bootstrap seed (default %(default)s)",
    "confidence": "CI level (default %(default)s)",
}
_FLAG_NAMES = {"time_bin_width": "--time-bin", "n_resamples": "--resamples"}
_KWARGS = {  # argparse keywords of the flags that need more than the default's type
    "k": {"type": str, "metavar": "LAGS"},
    "windows": {"type": _windows, "metavar": "W[,W...]"},
    "estimator": {"choices": ESTIMATORS},
    "match_on": {
        "type": lambda t: () if t.strip().lower() in ("none", "") else t,
        "metavar": "KEYS",
    },
    "time_bin_width": {"metavar": "STEPS"},
    "horizon_bins": {"type": _floats, "metavar": "EDGES"},
    "ipcw_strata": {"metavar": "KEYS"},
    "pac_range": {"metavar": "A..B"},
    "pac_min_cases": {"metavar": "N"},
    "pac_min_errors": {"metavar": "N"},
    "n_resamples": {"type": _int_at_least(0, MAX_RESAMPLES), "metavar": "RESAMPLES"},
}


def _add_option_flags(p: argparse.ArgumentParser) -> None:
    """One flag per :data:`OPTION_FLAGS` field, in the dataclass's order."""
    for f in (f for f in dataclasses.fields(MetricsOptions) if f.name in OPTION_FLAGS):
        kwargs = _KWARGS.get(f.name, {})
        if isinstance(f.default, bool):
            kwargs = {"action": "store_false" if f.default else "store_true", **kwargs}
        elif isinstance(f.default, int | float) and "type" not in kwargs:
            kind = float if isinstance(f.default, float) else _int_at_least(INT_FIELDS[f.name])
            kwargs = {"type": kind, **kwargs}
        prefix = "--no-" if f.default is True else "--"
        flag = _FLAG_NAMES.get(f.name, prefix + f.name.replace("_", "-"))
        p.add_argument(flag, dest=f.name, default=f.default, help=OPTION_FLAGS[f.name], **kwargs)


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
    add = p.add_argument
    add("log", metavar="LOG", help="step log (.jsonl or .csv)")
    levels = ("action", "subgoal", "both")
    add("--level", choices=levels, default="both", help="error level(s) to report (default: both)")
    add("--json", metavar="OUT", help="write the results as JSON")
    add("--plot", metavar="OUT.png", help="draw EPR-vs-k and PAC-vs-k with CI bands")
    compare = (
        "another model's log (repeatable): overlaid in the plot and compared with LOG "
        "(difference and relative reduction with CIs)"
    )
    add("--compare", metavar="OTHER_LOG", action="append", default=[], help=compare)
    labels = "model names, in order LOG, OTHER_LOG... (default: file names)"
    add("--label", action="append", default=[], help=labels)
    _add_option_flags(p)
    cases = "case times: first error (default) or first injected error"
    add("--cases", choices=CASES, default="first_error", help=cases)
    add("--no-context", action="store_true", help="ignore subgoal/horizon/family columns")
    by = "report per task family, horizon or task length (Table 6)"
    add("--group-by", choices=("family", "category", "horizon", "length"), help=by)
    bins = "bin edges for --group-by horizon/length, comma list"
    add("--bins", type=_floats, metavar="EDGES", help=bins)
    cols = "column names: " + ", ".join(f"{k} (default '{v}')" for k, v in DEFAULT_COLUMNS.items())
    add("--column", type=_column, action="append", default=[], metavar="LOGICAL=NAME", help=cols)
    fmt = "log format (default: from the extension)"
    add("--format", choices=("jsonl", "csv", "tsv"), help=fmt)
    base = "first step of each episode (default: the smallest step in the log)"
    add("--step-base", type=int, help=base)
    robustness = (
        "also run the matched estimator under several matching choices (none, each key, "
        "all keys, + time, other episodes only) and report the spread"
    )
    add("--robustness", action="store_true", help=robustness)
    add("--quiet", action="store_true", help="do not print the tables")
    debug = "show the traceback of an error (also: RECAPA_DEBUG=1)"
    add("--debug", action="store_true", help=debug)
    return p


def _labels(paths, given) -> list[str]:
    if given and len(given) != len(paths):
        raise OptionError(f"{len(given)} --label values for {len(paths)} logs")
    if given:
        return list(given)
    names = [os.path.splitext(os.path.basename(p))[0] for p in paths]
    return [n if names.count(n) == 1 else f"{n}#{i + 1}" for i, n in enumerate(names)]


def _cap_lags(opts: MetricsOptions, longest: int) -> tuple[MetricsOptions, list[str]]:
    """Drop lags and windows that no episode is long enough to show."""
    cap, episode = max(1, longest - 1), f"the longest episode ({longest} steps)"
    if opts.max_lag <= cap:
        return opts, []
    ks = tuple(k for k in opts.lags if k <= cap)
    if not ks:
        raise OptionError(
            f"--k {_span(opts.lags)}: no lag is shorter than {episode}; ask for lags up to {cap}"
        )
    changes, msgs = {}, []
    if len(ks) < len(opts.lags):
        changes["k"] = ks
        msgs.append(f"--k {_span(opts.lags)} exceeds {episode}: lags capped at {cap}")
    wins = tuple(w for w in opts.windows if w <= cap)
    if wins != opts.windows:
        changes["windows"] = wins
        msgs.append(f"--windows {[w for w in opts.windows if w > cap]} exceed {episode}: dropped")
    if opts.pac_range is not None and opts.pac_range[1] > cap:
        lo = min(opts.pac_range[0], max(1, cap - 1))
        hi = max(lo + 1, cap)
        changes["pac_range"] = (lo, hi)
        msgs.append(f"--pac-range {opts.pac_range[0]}..{opts.pac_range[1]} capped at {lo}..{hi}")
    return opts.replace(**changes), msgs


def _span(lags) -> str:
    lags = list(lags)
    if len(lags) > 6 or (len(lags) > 2 and lags == list(range(lags[0], lags[-1] + 1))):
        return f"{lags[0]}..{lags[-1]}"
    return ",".join(map(str, lags))


def _robustness(table, levels, args, opts) -> dict:
    if args.no_context or not table.context:
        raise OptionError("--robustness needs context columns (subgoal_id, horizon, family)")
    ctx, base = _context_kwargs(table, True), opts.replace(warn=False)
    return {
        lvl: matching_robustness(table.errors[lvl], table.lengths, level=lvl, options=base, **ctx)
        for lvl in levels
    }


def _compute(args, opts, out: list) -> tuple:
    """Read the logs and compute, appending the printed tables to ``out``; returns ``(JSON
    payload, results for the plot, levels, warning messages)``."""
    levels = ("action", "subgoal") if args.level == "both" else (args.level,)
    read = {"columns": dict(args.column), "format": args.format, "step_base": args.step_base}
    paths = [args.log, *args.compare]
    labels = _labels(paths, args.label)
    if args.group_by and args.compare:
        raise OptionError("--group-by works on one log; drop --compare")
    if args.bins and not args.group_by:
        raise OptionError("--bins needs --group-by horizon or length")
    steps = {"levels": levels, "cases": args.cases, "use_context": not args.no_context}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tables = [read_log(p, levels=levels, **read) for p in paths]
        opts, messages = _cap_lags(opts, max(int(t.lengths.max()) for t in tables))
        if args.group_by:
            by = "category" if args.group_by == "family" else args.group_by
            g = group_metrics(tables[0], by=by, bins=args.bins, options=opts, **steps)
            out.append(str(g))
            payload, results = g.to_dict(), list(g.groups.values())
        else:
            results = [
                metrics_from_steps(t, label=lab, options=opts.replace(seed=opts.seed + i), **steps)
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
            payload = models[results[0].label]
            if comps:
                payload = {"models": models, "comparisons": [c.to_dict() for c in comps]}
    messages.extend(str(w.message) for w in caught)
    return payload, results, levels, messages


def run(args) -> int:
    """Run the CLI on parsed arguments (exceptions propagate to run_cli): a log that cannot
    be used, too little memory or a missing plotting library is a RunError (exit status 1)."""
    try:
        opts = MetricsOptions(**{name: getattr(args, name) for name in OPTION_FLAGS})
        for path in filter(None, (args.json, args.plot)):
            check_writable(path)
        printed: list[str] = []
        payload, results, levels, messages = _compute(args, opts, printed)
        for m in messages:
            print(f"warning: {m}", file=sys.stderr)
        if args.json:
            write_text(args.json, json.dumps(payload, indent=2, allow_nan=False) + "\n")
            printed.append(f"wrote {args.json}")
        if args.plot:
            plot_curves(results, args.plot, levels=levels)
            printed.append(f"wrote {args.plot}")
    except OptionError:
        raise
    except MemoryError as exc:
        raise RunError(f"out of memory: {exc}") from exc
    except (ValueError, ImportError) as exc:
        raise RunError(str(exc) or type(exc).__name__) from exc
    if not args.quiet:
        print("\n".join(printed))
    return 0


def main(argv=None) -> int:
    """Entry point; returns the exit status (0, 1 = fault, 2 = usage, 141 = closed stdout)."""
    return run_cli(lambda a: run(build_parser().parse_args(a)), argv)
