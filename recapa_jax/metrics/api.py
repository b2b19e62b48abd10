"""The array interface: EPR, PAC and their summaries with bootstrap CIs.

``metrics_from_arrays`` computes every level at once (the bootstrap resamples
are shared between levels, so level differences are paired); ``error_propagation``
is the one-level form. See :mod:`recapa_jax.metrics.epr` for the estimator
definitions and :mod:`recapa_jax.metrics.pac` for PAC.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from .bootstrap import bootstrap_weights, percentile_ci
from .epr import CONTEXT_KEYS, MATCH_KEYS, STRATA_KEYS, evaluate, matching_cells, prepare_level
from .indicators import (
    _first_error_times,
    as_error_matrix,
    censoring_guard,
    encode_context_compact,
)
from .pac import auc_epr, auc_pac, least_squares_slope, pac_ratio, pac_slope
from .results import Estimate, LevelResult, MetricsResult

__all__ = ["DEFAULT_WINDOWS", "error_propagation", "metrics_from_arrays", "parse_lags"]

DEFAULT_WINDOWS = (3, 5)
ESTIMATORS = ("auto", "simple", "matched")
_ALIASES = {"family": "category", "subgoal_id": "subgoal"}


def parse_lags(k) -> tuple[int, ...]:
    """Normalise a lag request.

    Args:
      k: an int ``N`` (lags ``1..N``), an iterable of ints, or a string
        ``"A..B"`` / ``"A-B"`` / ``"1,2,5"`` / ``"N"``.

    Returns:
      sorted unique positive lags.
    """
    if isinstance(k, str):
        text = k.strip()
        try:
            for sep in ("..", ":"):
                if sep in text:
                    a, b = text.split(sep)
                    return parse_lags(range(int(a), int(b) + 1))
            if "-" in text.lstrip("-"):
                a, b = text.split("-", 1)
                return parse_lags(range(int(a), int(b) + 1))
            if "," in text:
                return parse_lags([int(x) for x in text.split(",") if x.strip()])
            return parse_lags(int(text))
        except ValueError as exc:
            if "lag" in str(exc):
                raise
            raise ValueError(
                f"cannot read lags from {k!r}; expected N, A..B, A-B or a comma list"
            ) from exc
    if isinstance(k, (int, np.integer)) and not isinstance(k, bool):
        if k < 1:
            raise ValueError(f"the largest lag must be >= 1; got k={k}")
        return tuple(range(1, int(k) + 1))
    if isinstance(k, Iterable):
        out = []
        for x in k:
            if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
                raise ValueError(f"lags must be positive integers; got {x!r}")
            out.append(int(x))
        if not out:
            raise ValueError("no lag requested (empty list)")
        return tuple(sorted(set(out)))
    raise ValueError(f"lags must be an int, an iterable of ints or a range string; got {k!r}")


def _positive_ints(values, name) -> tuple[int, ...]:
    try:
        vals = parse_lags(values)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    return vals


def _resolve(
    context_given: set,
    latent_given: bool,
    estimator: str,
    match_on,
    ipcw_strata,
):
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}; got {estimator!r}")
    if match_on is not None:
        if isinstance(match_on, str):
            match_on = tuple(x for x in match_on.replace("+", ",").split(",") if x.strip())
        match_on = tuple(_ALIASES.get(str(m).strip(), str(m).strip()) for m in match_on)
        for m in match_on:
            if m not in MATCH_KEYS:
                raise ValueError(f"unknown matching key {m!r}; expected some of {MATCH_KEYS}")
            if m in CONTEXT_KEYS and m not in context_given:
                raise ValueError(
                    f"match_on includes {m!r} but no '{m}' context was given "
                    f"(given: {sorted(context_given) or 'none'})"
                )
            if m == "latent" and not latent_given:
                raise ValueError("match_on includes 'latent' but no latent= array was given")
    if estimator == "auto":
        estimator = "matched" if (context_given or latent_given or match_on) else "simple"
    if estimator == "simple" and match_on:
        raise ValueError(
            f"match_on={match_on} applies to estimator='matched' only (estimator='simple')"
        )
    if estimator == "matched" and match_on is None:
        match_on = tuple(k for k in CONTEXT_KEYS if k in context_given)
        if latent_given:
            match_on += ("latent",)
    if estimator == "simple":
        match_on = ()
    if isinstance(ipcw_strata, str) and ipcw_strata == "auto":
        ipcw_strata = ("t0",) + tuple(k for k in ("category", "horizon") if k in context_given)
    else:
        if isinstance(ipcw_strata, str):
            ipcw_strata = tuple(x for x in ipcw_strata.replace("+", ",").split(",") if x.strip())
        ipcw_strata = tuple(_ALIASES.get(str(k).strip(), str(k).strip()) for k in ipcw_strata)
        for key in ipcw_strata:
            if key not in STRATA_KEYS:
                raise ValueError(
                    f"unknown IPCW stratum key {key!r}; expected some of {STRATA_KEYS}"
                )
            if key in CONTEXT_KEYS and key not in context_given:
                raise ValueError(f"ipcw_strata includes {key!r} but no '{key}' context was given")
    return estimator, tuple(match_on), tuple(ipcw_strata)


def _estimates(point, reps, n, reasons, confidence, ci_notes, name):
    """Build Estimates for the last axis of ``point [K']``, ``reps [R, K']``."""
    lo, hi, frac = percentile_ci(reps, confidence)
    out = []
    for j in range(point.shape[0]):
        reason = reasons[j]
        v = float(point[j])
        if not math.isfinite(v):
            lo_j = hi_j = float("nan")
            if reason is None:
                reason = "undefined"
        else:
            lo_j, hi_j = float(lo[j]), float(hi[j])
            if reps.shape[0] == 0:
                pass
            elif not math.isfinite(lo_j):
                reason = (
                    f"bootstrap CI undefined: the value is undefined in "
                    f"{100 * (1 - frac[j]):.0f}% of resamples"
                )
            elif frac[j] < 1:
                ci_notes.append(
                    f"{name[j]}: CI from the {100 * frac[j]:.1f}% of resamples where it is defined"
                )
        out.append(Estimate(v, (lo_j, hi_j), int(n[j]), reason))
    return out


def _level_result(level, prep, pt, rep, settings, censor, ks, windows, pac_lags, L, t0):
    eps = settings["pac_eps"]
    conf = settings["confidence"]
    n_cases = prep.n_cases
    notes: list[str] = []
    ci_notes: list[str] = []

    def derived(d):
        q, epr = d["q"], d["epr"]
        pr = pac_ratio(q, eps)
        zero = np.zeros(q.shape[0])
        ki = np.asarray(ks) - 1
        out = {
            "q": q,
            "p_ctrl": d["p_ctrl"],
            "epr": epr,
            "pac_ratio": pr,
            "auc_epr": np.stack([auc_epr(epr, w) for w in windows] + [zero], axis=-1)[..., :-1],
            "auc_pac": np.stack([auc_pac(pr, w) for w in windows] + [zero], axis=-1)[..., :-1],
            "pac_slope": pac_slope(q, pac_lags, eps),
            "epr_slope": (
                least_squares_slope(np.asarray(ks), epr[:, ki])
                if len(ks) >= 2
                else np.full(epr.shape[0], np.nan)
            ),
        }
        return out

    P = derived(pt)
    R = derived(rep)
    P = {k: v[0] for k, v in P.items()}

    # --- reasons for undefined numbers ---
    rem = (L - 1 - t0)[t0 >= 0]
    max_rem = int(rem.max()) if rem.size else -1
    n_case_k = pt["n_case"][0]
    n_epr_k = pt["n_epr"][0]
    n_ctrl_k = pt["n_ctrl"][0]
    no_cases = f"no episode has an error at level '{level}' (no cases)"

    def q_reason(k):
        if n_cases == 0:
            return no_cases
        if not math.isfinite(P["q"][k - 1]):
            if n_case_k[k - 1] == 0:
                return (
                    f"no case observed at lag {k}: every episode with an error ends before "
                    f"t0+{k} (largest remaining horizon {max_rem})"
                )
            return f"q({k}) undefined: IPCW strata with observed cases carry no weight"
        return None

    def p_reason(k):
        if math.isfinite(P["p_ctrl"][k - 1]):
            return None
        if settings["estimator"] == "simple":
            return (
                f"no control step at lag {k} (an error-free prefix step t~ with t~+{k} inside "
                "its episode)"
            )
        return (
            f"no case observed at lag {k} has a matching control "
            f"(match_on={list(settings['match_on'])})"
        )

    def epr_reason(k):
        return (
            q_reason(k) or p_reason(k) or (None if math.isfinite(P["epr"][k - 1]) else "undefined")
        )

    def pac_reason(k):
        r = q_reason(k)
        if r:
            return r
        r1 = q_reason(1)
        if r1:
            return f"q(1) undefined: {r1}"
        if not math.isfinite(P["pac_ratio"][k - 1]):
            return "q(1) = 0 (no error right after any first error) and pac_eps = 0"
        return None

    def window_reason(fn, name, w):
        bad = [k for k in range(1, w + 1) if fn(k)]
        if bad:
            return f"{name}_k undefined for k={bad}: {fn(bad[0])}"
        return None

    ki = [k - 1 for k in ks]
    sel = lambda arr: arr[..., ki]  # noqa: E731
    epr_est = _estimates(
        sel(P["epr"]),
        sel(R["epr"]),
        n_epr_k[ki],
        [epr_reason(k) for k in ks],
        conf,
        ci_notes,
        [f"EPR_{k}" for k in ks],
    )
    pac_est = _estimates(
        sel(P["pac_ratio"]),
        sel(R["pac_ratio"]),
        n_case_k[ki],
        [pac_reason(k) for k in ks],
        conf,
        ci_notes,
        [f"PAC_{k}" for k in ks],
    )
    q_est = _estimates(
        sel(P["q"]),
        sel(R["q"]),
        n_case_k[ki],
        [q_reason(k) for k in ks],
        conf,
        ci_notes,
        [f"q({k})" for k in ks],
    )
    p_est = _estimates(
        sel(P["p_ctrl"]),
        sel(R["p_ctrl"]),
        n_ctrl_k[ki],
        [p_reason(k) for k in ks],
        conf,
        ci_notes,
        [f"p_ctrl({k})" for k in ks],
    )
    nW = np.full(len(windows), n_cases)
    auc_e = _estimates(
        P["auc_epr"],
        R["auc_epr"],
        nW,
        [window_reason(epr_reason, "EPR", w) for w in windows],
        conf,
        ci_notes,
        [f"AUC-EPR_{w}" for w in windows],
    )
    auc_p = _estimates(
        P["auc_pac"],
        R["auc_pac"],
        nW,
        [window_reason(pac_reason, "PAC", w) for w in windows],
        conf,
        ci_notes,
        [f"AUC-PAC_{w}" for w in windows],
    )
    slope_reason = None
    bad = [int(d) for d in pac_lags if q_reason(int(d))]
    if bad:
        slope_reason = f"q(D) undefined for D={bad}: {q_reason(bad[0])}"
    elif not math.isfinite(P["pac_slope"]):
        slope_reason = "ln q(D) undefined (q(D) = 0 with pac_eps = 0)"
    (pac_s,) = _estimates(
        P["pac_slope"][None],
        R["pac_slope"][:, None],
        [n_cases],
        [slope_reason],
        conf,
        ci_notes,
        ["PAC slope"],
    )
    er = None
    if len(ks) < 2:
        er = "the EPR slope needs at least two lags"
    else:
        badk = [k for k in ks if epr_reason(k)]
        if badk:
            er = f"EPR_k undefined for k={badk}: {epr_reason(badk[0])}"
    (epr_s,) = _estimates(
        P["epr_slope"][None],
        R["epr_slope"][:, None],
        [n_cases],
        [er],
        conf,
        ci_notes,
        ["EPR slope"],
    )

    # --- notes ---
    q1 = P["q"][0]
    if eps > 0 and math.isfinite(q1) and q1 < eps:
        notes.append(
            f"q(1) = {q1:.3g} < pac_eps = {eps:g}: PAC_k = q(k) / max(q(1), eps) is regularised"
        )
    qd = P["q"][np.asarray(pac_lags) - 1]
    clamped = [int(d) for d, v in zip(pac_lags, qd, strict=True) if math.isfinite(v) and v < eps]
    if eps > 0 and clamped:
        notes.append(f"PAC slope: ln q(D) floored at ln(pac_eps={eps:g}) for D={clamped}")
    if settings["ipcw"]:
        cov = pt["ipcw_coverage"][0]
        low = [k for k in ks if math.isfinite(cov[k - 1]) and cov[k - 1] < 1]
        if low:
            worst = min(cov[k - 1] for k in low)
            notes.append(
                f"IPCW positivity: at lags {low} some strata have no observed case "
                f"(lowest coverage {worst:.1%} of cases); the estimate covers the rest"
            )
    if censor.flagged:
        notes.append(
            f"censoring guard: lags/windows {list(censor.flagged)} are not below the "
            f"{censor.quantile:.0%} quantile of T - t0 ({censor.remaining_horizon_q:g}); "
            f"safe up to {censor.max_safe_lag}"
        )
    if settings["estimator"] == "matched":
        unmatched = [k for k in ks if n_case_k[k - 1] > 0 and n_epr_k[k - 1] < n_case_k[k - 1]]
        if unmatched:
            k = unmatched[0]
            notes.append(
                f"matching: at lags {unmatched} some observed cases have no control "
                f"(k={k}: {int(n_epr_k[k - 1])} of {int(n_case_k[k - 1])} matched)"
            )
    notes.extend(dict.fromkeys(ci_notes))

    replicates = {
        "epr": sel(R["epr"]),
        "pac_ratio": sel(R["pac_ratio"]),
        "case_rate": sel(R["q"]),
        "control_rate": sel(R["p_ctrl"]),
        "auc_epr": R["auc_epr"],
        "auc_pac": R["auc_pac"],
        "pac_slope": R["pac_slope"],
        "epr_slope": R["epr_slope"],
    }
    diagnostics = {
        "ipcw_coverage": {k: float(pt["ipcw_coverage"][0][k - 1]) for k in ks},
        "matched_case_rate": {k: float(pt["q_matched"][0][k - 1]) for k in ks},
        "n_controls": {k: float(n_ctrl_k[k - 1]) for k in ks},
        "n_cases_observed": {k: float(n_case_k[k - 1]) for k in ks},
    }
    s = dict(settings)
    s.update({k: v for k, v in prep.info.items() if k.startswith("n_")})
    return LevelResult(
        level=level,
        n_episodes=prep.n_episodes,
        n_cases=n_cases,
        epr=dict(zip(ks, epr_est, strict=True)),
        pac_ratio=dict(zip(ks, pac_est, strict=True)),
        case_rate=dict(zip(ks, q_est, strict=True)),
        control_rate=dict(zip(ks, p_est, strict=True)),
        auc_epr=dict(zip(windows, auc_e, strict=True)),
        auc_pac=dict(zip(windows, auc_p, strict=True)),
        pac_slope=pac_s,
        epr_slope=epr_s,
        settings=s,
        censoring=censor,
        diagnostics=diagnostics,
        notes=notes,
        replicates=replicates,
    )


def metrics_from_arrays(
    errors: Mapping,
    lengths=None,
    *,
    mask=None,
    subgoal=None,
    horizon=None,
    category=None,
    latent=None,
    case_times: Mapping | None = None,
    k=10,
    windows=DEFAULT_WINDOWS,
    estimator: str = "auto",
    match_on=None,
    ipcw: bool = True,
    ipcw_strata="auto",
    ipcw_t0_bins: int = 4,
    pac_range=None,
    pac_eps: float = 1e-3,
    exclude_own_episode: bool = False,
    n_neighbors: int = 1,
    metric: str = "euclidean",
    time_bin_width: int = 10,
    horizon_bins=None,
    max_latent_pairs: int = 20_000_000,
    n_resamples: int = 1000,
    seed: int = 0,
    confidence: float = 0.95,
    censoring_quantile: float = 0.25,
    warn: bool = True,
    label: str = "model",
) -> MetricsResult:
    """EPR, PAC and summaries with bootstrap CIs for several error levels at once.

    Shapes: ``E`` episodes padded to ``T`` steps, ``D`` latent size.

    Args:
      errors: level name -> ``[E, T]`` 0/1 error indicators (e.g.
        ``{"action": ea, "subgoal": es}``); all levels share lengths and context.
      lengths: ``[E]`` valid steps per episode (or ``mask [E, T]``; neither = all ``T``).
      subgoal: ``[E, T]`` (or ``[E]``) subgoal id per step (matching / strata key).
      horizon: ``[E]`` (or ``[E, T]``) task horizon; binned by ``horizon_bins`` edges if given.
      category: ``[E]`` (or ``[E, T]``) scene / task category, e.g. the task family.
      latent: ``[E, T, D]`` latent state per step (nearest-neighbour matching).
      case_times: level -> ``[E]`` case times overriding the first error (e.g.
        injected errors; ``-1`` = no case). Each must be an error with no earlier error.
      k: lags to report: int ``N`` (``1..N``), list, or ``"A..B"``.
      windows: ``W`` for AUC-EPR_W / AUC-PAC_W (default 3, 5).
      estimator: ``"simple"`` (main text), ``"matched"`` (Appendix E) or ``"auto"``
        (matched when any context is given).
      match_on: matching keys, some of ``subgoal, horizon, category, time, latent``
        (default: every context given). ``()`` = one cell of all controls.
      ipcw: inverse-probability-of-censoring weighting of the cases.
      ipcw_strata: keys of ``t0, subgoal, horizon, category`` ("auto": ``t0`` plus
        category and horizon when given).
      ipcw_t0_bins: quantile bins of ``t0`` for the ``t0`` stratum.
      pac_range: ``(lo, hi)`` lags of the PAC slope fit (default ``(1, max k)``).
      pac_eps: epsilon of the PAC regularisation (0 = none; NaN with a reason instead).
      exclude_own_episode: matched controls from other episodes only.
      n_neighbors, metric: latent matching (``"euclidean"`` or ``"cosine"``).
      time_bin_width: steps per bin of the ``time`` matching key.
      horizon_bins: bin edges for ``horizon``.
      max_latent_pairs: guard on the size of one cell's latent distance matrix.
      n_resamples, seed, confidence: bootstrap over episodes (0 resamples = no CIs).
      censoring_quantile: the guard's quantile of ``T - t0`` (0.25 in the paper).
      warn: emit :class:`CensoringWarning` when a lag or window is not below it.
      label: model name used in tables, plots and comparisons.

    Returns:
      :class:`MetricsResult` with one :class:`LevelResult` per level.

    Raises:
      ValueError: malformed arrays (non-binary values, bad shapes, ragged input)
        or options (unknown keys, missing context, bad lags).
    """
    if not isinstance(errors, Mapping) or not errors:
        raise ValueError("errors must be a non-empty mapping level -> [E, T] array")
    ks = parse_lags(k)
    windows = _positive_ints(list(windows), "windows") if windows else ()
    if pac_range is None:
        pac_range = (1, max(2, max(ks)))
    lo, hi = (int(x) for x in pac_range)
    if lo < 1 or hi <= lo:
        raise ValueError(f"pac_range must be (lo, hi) with 1 <= lo < hi; got {pac_range}")
    pac_lags = np.arange(lo, hi + 1)
    if n_resamples < 0:
        raise ValueError(f"n_resamples must be >= 0; got {n_resamples}")
    if pac_eps < 0:
        raise ValueError(f"pac_eps must be >= 0; got {pac_eps}")
    if metric not in ("euclidean", "cosine"):
        raise ValueError(f"metric must be 'euclidean' or 'cosine'; got {metric!r}")
    if n_neighbors < 1 or time_bin_width < 1 or ipcw_t0_bins < 1:
        raise ValueError("n_neighbors, time_bin_width and ipcw_t0_bins must be >= 1")
    K = max(max(ks), max(windows, default=1), hi)

    levels = {}
    shape = None
    L = None
    for name, arr in errors.items():
        e, L_i = as_error_matrix(arr, lengths, mask, name=f"errors['{name}']")
        if shape is None:
            shape, L = e.shape, L_i
        elif e.shape != shape:
            raise ValueError(f"errors['{name}'] has shape {e.shape}; other levels have {shape}")
        levels[name] = e
    E, T = shape
    if E == 0 or T == 0:
        raise ValueError(f"errors has shape {shape}: no episodes or no steps to measure")
    contexts = {}
    for key, val in (("subgoal", subgoal), ("horizon", horizon), ("category", category)):
        if val is not None:
            contexts[key] = encode_context_compact(
                val, L, T, name=key, bins=horizon_bins if key == "horizon" else None
            )
    if latent is not None:
        latent = np.asarray(latent)
        if latent.ndim != 3 or latent.shape[:2] != (E, T):
            raise ValueError(f"latent has shape {latent.shape}; expected ({E}, {T}, D)")
        if not np.all(np.isfinite(latent[np.arange(T)[None, :] < L[:, None]])):
            raise ValueError("latent has NaN/inf at a valid step")
    estimator_r, match_r, strata_r = _resolve(
        set(contexts), latent is not None, estimator, match_on, ipcw_strata
    )
    settings = {
        "estimator": estimator_r,
        "match_on": list(match_r),
        "exclude_own_episode": bool(exclude_own_episode),
        "n_neighbors": int(n_neighbors),
        "metric": metric,
        "time_bin_width": int(time_bin_width),
        "horizon_bins": None if horizon_bins is None else [float(b) for b in horizon_bins],
        "ipcw": bool(ipcw),
        "ipcw_strata": list(strata_r) if ipcw else [],
        "ipcw_t0_bins": int(ipcw_t0_bins),
        "lags": list(ks),
        "windows": list(windows),
        "pac_range": [lo, hi],
        "pac_eps": float(pac_eps),
        "n_resamples": int(n_resamples),
        "seed": int(seed),
        "confidence": float(confidence),
        "censoring_quantile": float(censoring_quantile),
        "cases": "first_error",
        "control_definition": (
            "error-free prefix steps (e = 0 up to and including t~) with t~+k inside the episode"
        ),
    }

    cells = None
    if estimator_r == "matched":
        cells = matching_cells(contexts, match_r, E, T, time_bin_width)
    preps = {}
    t0s = {}
    censors = {}
    level_settings = {}
    for name, e in levels.items():
        first = _first_error_times(e)
        t0 = first
        s = dict(settings)
        if case_times is not None and name in case_times:
            t0 = _check_case_times(case_times[name], e, L, first, name)
            s["cases"] = "given"
        t0s[name] = t0
        preps[name] = prepare_level(
            e,
            L,
            t0,
            K,
            estimator=estimator_r,
            contexts=contexts,
            latent=latent,
            match_on=match_r,
            ipcw=ipcw,
            ipcw_strata=strata_r,
            t0_bins=ipcw_t0_bins,
            time_bin_width=time_bin_width,
            exclude_own_episode=exclude_own_episode,
            n_neighbors=n_neighbors,
            metric=metric,
            max_latent_pairs=max_latent_pairs,
            first_error=first,
            cells=cells,
        )
        censors[name] = censoring_guard(
            t0, L, list(ks) + list(windows), quantile=censoring_quantile, warn=warn, label=name
        )
        level_settings[name] = s

    point = {name: evaluate(p, np.ones((1, E), dtype=np.float64)) for name, p in preps.items()}
    blocks: dict = {name: [] for name in preps}
    for W in bootstrap_weights(E, n_resamples, seed, dtype=np.uint8):
        for name, p in preps.items():
            blocks[name].append(evaluate(p, W, counts=False))
    out = {}
    for name, p in preps.items():
        if blocks[name]:
            rep = {key: np.concatenate([b[key] for b in blocks[name]]) for key in point[name]}
        else:
            rep = {key: np.zeros((0,) + v.shape[1:]) for key, v in point[name].items()}
        out[name] = _level_result(
            name,
            p,
            point[name],
            rep,
            level_settings[name],
            censors[name],
            ks,
            windows,
            pac_lags,
            L,
            t0s[name],
        )
    return MetricsResult(levels=out, label=label)


def _check_case_times(ct, e, L, first, name) -> np.ndarray:
    ct = np.asarray(ct)
    E = e.shape[0]
    if ct.shape != (E,) or not np.issubdtype(ct.dtype, np.integer):
        raise ValueError(f"case_times['{name}'] must be [E]={E} integers (-1 = no case)")
    ct = ct.astype(np.int64)
    has = ct >= 0
    if np.any(ct[has] >= L[has]) or np.any(ct < -1):
        i = int(np.flatnonzero((has & (ct >= L)) | (ct < -1))[0])
        raise ValueError(f"case_times['{name}'][{i}] = {ct[i]} is not a step of episode {i}")
    idx = np.flatnonzero(has)
    not_err = idx[~e[idx, ct[idx]]]
    if not_err.size:
        i = int(not_err[0])
        raise ValueError(f"case_times['{name}'][{i}] = {ct[i]} is not an error step (e = 0 there)")
    prior = idx[first[idx] < ct[idx]]
    if prior.size:
        i = int(prior[0])
        raise ValueError(
            f"case_times['{name}'][{i}] = {ct[i]} but episode {i} has an earlier error at step "
            f"{first[i]}; a case must be a first error ({prior.size} such episodes)"
        )
    return ct


def error_propagation(
    errors,
    lengths=None,
    *,
    mask=None,
    level: str = "action",
    case_times=None,
    **options,
) -> LevelResult:
    """EPR, PAC and summaries with bootstrap CIs for one error level.

    Args:
      errors: ``[E, T]`` 0/1 error indicators.
      lengths: ``[E]`` valid steps per episode (or ``mask [E, T]``).
      level: name of the level in the result.
      case_times: ``[E]`` case times overriding the first error (``-1`` = no case).
      **options: everything :func:`metrics_from_arrays` takes (``k``, ``estimator``,
        ``subgoal``, ``horizon``, ``category``, ``latent``, ``match_on``, ``ipcw``, ...).

    Returns:
      :class:`LevelResult`.
    """
    ct = None if case_times is None else {level: case_times}
    res = metrics_from_arrays({level: errors}, lengths, mask=mask, case_times=ct, **options)
    return res[level]
