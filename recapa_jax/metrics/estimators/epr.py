"""EPR estimators as weighted sums of per-episode sufficient statistics.

Definitions (0-based steps; see :mod:`recapa_jax.metrics.estimators.indicators`):

*Cases.* Every episode ``i`` with an error has one case ``(i, t0_i)`` at its
first error. Lag ``k`` is observed iff ``t0_i + k < L_i``; the case outcome is
``e_i[t0_i + k]``. The case probability is

    q(k) = P(e_{t0+k} = 1 | e_{t0} = 1),

estimated over the cases observed at lag ``k``.

*Inverse-probability-of-censoring weighting (IPCW).* A case whose episode ends
before ``t0 + k`` is censored at lag ``k``. With IPCW on, cases are split into
strata ``s`` (quantile bins of ``t0`` plus, by default, the category and horizon
context at ``t0``); the probability of being observed at lag ``k`` in stratum
``s`` is estimated by ``M_s(k) / N_s`` (observed / all cases of the stratum) and
each observed case is weighted by its inverse (the Hajek form):

    q_ipcw(k) = sum_s N_s * Y_s(k) / M_s(k)  /  sum_{s: M_s(k) > 0} N_s.

This is unbiased when censoring is independent of the outcome within strata.
A stratum with no observed case at lag ``k`` (positivity) hands its cases to the
covered ``t0`` bins of the same context (its *coarse* stratum, the keys other
than ``t0``); a coarse stratum with no observed case at all drops out, and its
share of the cases is reported as ``1 - ipcw_coverage``. With IPCW off,
``q(k)`` is the plain fraction over observed cases (complete-case analysis).

*Simple estimator (main text).* Controls are all *error-free prefix* steps
``(j, t~)`` of all episodes: ``e_j[0..t~] = 0`` (so ``t~ < t0_j``, or any step of
an episode without errors) with ``t~ + k < L_j``. The control probability is
the pooled fraction ``p(k) = #{controls with e_j[t~+k] = 1} / #controls`` and
``EPR_k = q(k) - p(k)``. Conditioning on an error-free history (not only on
``e_{t~} = 0``) makes the reference time the same kind of moment as a first
error: for a Markov error chain with ``P(1->1) = a`` and ``P(0->1) = b``,
``q(k) = P^k(1, 1)`` and ``p(k) = P^k(0, 1)``, so ``EPR_k = (a - b)^k`` exactly.

*Matched case-control estimator (Appendix E).* Each case is compared with
controls that also satisfy ``e_{t~} = 0`` with no prior error and ``t~ + k <= L_j
- 1`` and share its context ``phi``: exact matching on the chosen keys of
``subgoal`` (id at ``t0`` vs at ``t~``), ``horizon`` (or its bin), ``category``,
``time`` (step bin), plus optionally ``latent`` (nearest neighbours in a
latent-state vector, within the exact cell). Then

    EPR_k = sum_i w_i (e_i[t0_i+k] - r_i(k)) / sum_i w_i

over the cases observed at lag ``k`` that have at least one control, where
``w_i`` is the IPCW weight (1 without IPCW) and ``r_i(k)`` the error rate of
case ``i``'s controls at lag ``k``:

- exact keys only (default): ``r_i`` is the pooled rate of *all* eligible
  controls of the cell (variable-ratio exact matching). The case's own
  error-free prefix counts among them (it is one episode among many in a cell),
  which keeps the estimator a weighted sum, so the bootstrap resamples cases
  *and* controls. ``exclude_own_episode=True`` drops the case's own episode
  (the paper's "from another trajectory j").
- ``latent`` in ``match_on``: ``r_i`` is the mean outcome of the
  ``n_neighbors`` nearest eligible controls from other episodes.

With ``exclude_own_episode`` or latent matching, each case's control set is
fixed once and the bootstrap resamples cases with their control rates held
fixed (it ignores control sampling noise, small when controls outnumber cases).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .indicators import factorize

__all__ = [
    "CONTEXT_KEYS",
    "MATCH_KEYS",
    "STRATA_KEYS",
    "PreparedLevel",
    "estimate_rates",
    "matching_cells",
    "prepare_level",
]

CONTEXT_KEYS = ("subgoal", "horizon", "category")
MATCH_KEYS = ("subgoal", "horizon", "category", "time", "latent")
STRATA_KEYS = ("t0", "subgoal", "horizon", "category")


@dataclass
class PreparedLevel:
    """Sufficient statistics of one error level (internal; built by :func:`prepare_level`).

    Shapes: ``n_c`` cases, ``G`` case groups (stratum x cell), ``S`` strata,
    ``n_r`` control rows, ``n_cells`` matching cells, ``K`` lags ``1..K``.
    """

    mode: str  # "simple" | "pooled" | "fixed"
    K: int
    n_episodes: int
    n_cases: int
    case_episode: np.ndarray  # [n_c] episode index, sorted by group
    case_cols: np.ndarray  # [n_c, C]: 1, obs(K), y(K) [, obs*m(K), y*m(K), obs*m*r(K)]
    group_bounds: np.ndarray  # [G + 1]
    group_stratum: np.ndarray  # [G] (groups sorted by stratum)
    stratum_starts: np.ndarray  # [S] first group of each stratum
    stratum_coarse: np.ndarray  # [S] coarse stratum (strata keys without t0) of each stratum
    group_cell: np.ndarray  # [G] matching cell of each group ("pooled" mode), else 0
    ctrl_episode: np.ndarray | None  # [n_r], sorted by cell (None: row i = episode i)
    ctrl_cols: np.ndarray  # [n_r, 2K]: eligible controls(K), control errors(K)
    ctrl_bounds: np.ndarray  # [n_cells + 1]
    info: dict = field(default_factory=dict)
    _cast: dict = field(default_factory=dict, repr=False)

    def cols(self, which: str, dtype) -> np.ndarray:
        key = (which, np.dtype(dtype).str)
        if key not in self._cast:
            src = self.case_cols if which == "case" else self.ctrl_cols
            self._cast[key] = np.ascontiguousarray(src, dtype=dtype)
        return self._cast[key]


def _at(code: np.ndarray, i: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Value of a per-episode ``[E]`` or per-step ``[E, T]`` code at steps ``(i, t)``."""
    return code[i] if code.ndim == 1 else code[i, t]


def _combine_codes(code_list: list[np.ndarray], E: int, T: int) -> np.ndarray:
    """Mixed-radix combination of ``[E]`` / ``[E, T]`` codes (>= 0 on valid steps).

    Returns an ``[E, T]`` int64 array (a broadcast view when every part is
    per-episode); the values are *not* compact and are read on valid steps only.
    """
    ep = _combine_keys([c for c in code_list if c.ndim == 1], E)
    steps = [c for c in code_list if c.ndim == 2]
    if not steps:
        return np.broadcast_to(ep[:, None], (E, T))
    radix = int(ep.max(initial=0)) + 1
    sizes = [int(c.max(initial=0)) + 1 for c in steps]
    total = radix * int(np.prod(sizes, dtype=np.float64))
    dtype = np.int32 if total < (1 << 31) else np.int64
    grid = ep.astype(dtype)[:, None]
    for c, n in zip(steps, sizes, strict=True):
        if radix * n >= (1 << 62):
            grid = factorize(np.maximum(grid, 0).reshape(-1)).reshape(E, T)
            radix = int(grid.max(initial=0)) + 1
        grid = grid * dtype(n) + np.maximum(c, 0).astype(dtype, copy=False)
        radix *= n
    return np.broadcast_to(grid, (E, T))


def matching_cells(contexts: dict, match_on, E: int, T: int, time_bin_width: int) -> np.ndarray:
    """Raw matching cell of every step, ``[E, T]`` int (shared by the error levels).

    Two steps are in the same cell iff they agree on every exact key of
    ``match_on`` (``latent`` is not an exact key). Values are not compact.
    """
    codes = [contexts[k] for k in match_on if k in CONTEXT_KEYS]
    if "time" in match_on:
        codes.append(np.broadcast_to(np.arange(T)[None, :] // time_bin_width, (E, T)))
    return _combine_codes(codes, E, T)


def _case_basic(e, L, t0_c, case_idx, K):
    """Per-case observed mask and outcome at lags 1..K: ``obs, y [n_c, K]`` bool."""
    T = e.shape[1]
    lags = np.arange(1, K + 1)
    tk = t0_c[:, None] + lags[None, :]
    obs = tk < L[case_idx][:, None]
    y = e[case_idx[:, None], np.minimum(tk, T - 1)] & obs
    return obs, y


def _run_controls(e, L, rows, start, end, K) -> np.ndarray:
    """Control counts ``c(k)`` and control errors ``y(k)``, ``[n, 2K]``, of the error-free
    runs ``[start, end)`` of episodes ``rows`` (``[n]`` each), lags 1..K.

    A run of episode ``j`` holds ``c(k) = max(0, min(end, L_j - k) - start)`` eligible
    controls whose outcomes sum to ``S_j[min(end, L_j - k) + k] - S_j[start + k]``
    (``S`` = prefix sums of ``e``), so the cost is per run, not per step.
    """
    E, T = e.shape
    S = np.zeros((E, T + 1), dtype=np.int32)
    np.cumsum(e, axis=1, dtype=np.int32, out=S[:, 1:])
    Lr = L[rows]
    cols = np.zeros((rows.size, 2 * K))
    for k in range(1, K + 1):
        hi = np.minimum(end, Lr - k)
        c = np.maximum(hi - start, 0)
        y = np.where(c > 0, S[rows, np.clip(hi + k, 0, T)] - S[rows, np.minimum(start + k, T)], 0)
        cols[:, k - 1] = c
        cols[:, K + k - 1] = y
    return cols


def _pooled_control_rows(e, L, f, cell, case_cell_raw, K):
    """Control counts and errors per (episode, cell), lags 1..K: the error-free prefix
    of each episode cut into runs of constant cell (:func:`_run_controls`).

    Args:
      e, L, f: errors ``[E, T]``, lengths ``[E]``, error-free prefix lengths ``[E]``.
      cell: ``[E, T]`` raw cell values; case_cell_raw: ``[n_c]`` raw cells of the cases.

    Returns:
      ``(row_episode [n_r], row_cell [n_r], cols [n_r, 2K], case_cell [n_c], n_cells, keys)``
      with compact cells shared by rows and cases, rows sorted by (episode, cell),
      ``keys = row_episode * n_cells + row_cell``.
    """
    # runs start in the error-free prefix where the cell changes (and at step 0)
    start = np.arange(e.shape[1])[None, :] < f[:, None]
    start[:, 1:] &= cell[:, 1:] != cell[:, :-1]
    rj, rs = np.nonzero(start)
    same_next = np.r_[rj[1:] == rj[:-1], False]
    re = np.where(same_next, np.r_[rs[1:], 0], f[rj])
    rc_raw = cell[rj, rs]
    codes = factorize(np.r_[rc_raw, case_cell_raw])
    rc, case_cell = codes[: rc_raw.size], codes[rc_raw.size :]
    n_cells = int(codes.max()) + 1 if codes.size else 1
    run_cols = _run_controls(e, L, rj, rs, re, K)
    key = rj.astype(np.int64) * n_cells + rc
    if key.size and np.all(key[1:] > key[:-1]):
        uniq, inv = key, np.arange(key.size)
    else:
        uniq, inv = np.unique(key, return_inverse=True)
        inv = inv.reshape(-1)
    cols = np.zeros((uniq.size, 2 * K))
    for j in range(2 * K):
        cols[:, j] = np.bincount(inv, weights=run_cols[:, j], minlength=uniq.size)
    return uniq // n_cells, uniq % n_cells, cols, case_cell, n_cells, uniq


def _latent_rates(e, L, f, cell, latent, case_idx, t0_c, case_cell, K, options):
    """Nearest-neighbour control rates within exact cells: ``r, has [n_c, K]``."""
    n_neighbors, metric, max_pairs = options.n_neighbors, options.metric, options.max_latent_pairs
    T = e.shape[1]
    pj, pt = np.nonzero(np.arange(T)[None, :] < f[:, None])  # error-free prefix steps
    pc = cell[pj, pt]
    n_c = case_idx.size
    rates = np.zeros((n_c, K))
    has = np.zeros((n_c, K), dtype=bool)
    order = np.argsort(pc, kind="stable")
    pj, pt, pc = pj[order], pt[order], pc[order]
    for g in np.unique(case_cell):
        ci = np.flatnonzero(case_cell == g)
        a, b = np.searchsorted(pc, g, side="left"), np.searchsorted(pc, g, side="right")
        if b == a:
            continue
        cj, ct = pj[a:b], pt[a:b]
        if ci.size * (b - a) > max_pairs:
            raise ValueError(
                f"latent matching would compare {ci.size} cases with {b - a} control steps in one "
                f"cell ({ci.size * (b - a)} pairs > max_latent_pairs={max_pairs}); add exact keys "
                "to match_on or raise max_latent_pairs"
            )
        zc = latent[cj, ct].astype(np.float64)
        zq = latent[case_idx[ci], t0_c[ci]].astype(np.float64)
        if metric == "cosine":
            unit = lambda z: z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
            d = 1.0 - unit(zq) @ unit(zc).T
        else:
            d = (zq**2).sum(1)[:, None] + (zc**2).sum(1)[None, :] - 2.0 * zq @ zc.T
            d = np.maximum(d, 0.0)
        d[case_idx[ci][:, None] == cj[None, :]] = np.inf  # controls come from other episodes
        for k in range(1, K + 1):
            elig = ct + k < L[cj]
            outc = e[cj, np.minimum(ct + k, T - 1)] & elig
            dk = np.where(elig[None, :], d, np.inf)
            m = min(n_neighbors, dk.shape[1])  # with m = every control: all, in some order
            nn = np.argpartition(dk, m - 1, axis=1)[:, :m]
            dn = np.take_along_axis(dk, nn, axis=1)
            ok = np.isfinite(dn)
            cnt = ok.sum(1)
            s = (outc[nn] & ok).sum(1)
            has[ci, k - 1] = cnt > 0
            rates[ci, k - 1] = np.where(cnt > 0, s / np.maximum(cnt, 1), 0.0)
    return rates, has


def _combine_keys(parts: list, n: int) -> np.ndarray:
    """Compact codes, in sorted order, of ``n >= 1`` rows' key tuples (``parts``: one
    ``[n]`` key each)."""
    code = np.zeros(n, dtype=np.int64)
    for p in parts:
        pinv = factorize(p)
        code = code * (int(pinv.max()) + 1) + pinv
    return factorize(code)


def _t0_bins(t0_c: np.ndarray, n_bins: int) -> np.ndarray:
    if n_bins <= 1 or t0_c.size == 0:
        return np.zeros(t0_c.size, dtype=np.int64)
    qs = np.quantile(t0_c, np.linspace(0, 1, n_bins + 1)[1:-1])
    edges = np.unique(qs)
    return np.searchsorted(edges, t0_c, side="right").astype(np.int64)


def prepare_level(
    e: np.ndarray,
    L: np.ndarray,
    t0: np.ndarray,
    K: int,
    *,
    estimator: str,
    contexts: dict,
    latent: np.ndarray | None,
    match_on: tuple,
    ipcw_strata: tuple | None,
    options,
    first_error: np.ndarray | None = None,
    cells: np.ndarray | None = None,
) -> PreparedLevel:
    """Build the sufficient statistics of one level (lags ``1..K``).

    Args:
      e: ``[E, T]`` bool errors (False on padding); L: ``[E]`` lengths;
      t0: ``[E]`` case times (``-1`` = no case; ``e[i, t0_i]`` must be 1).
      contexts: name -> ``[E]`` or ``[E, T]`` int codes for the given keys of
        :data:`CONTEXT_KEYS`; latent: ``[E, T, D]`` or None.
      ipcw_strata: the resolved IPCW strata keys (None = IPCW off).
      options: a :class:`~recapa_jax.metrics.MetricsOptions` (its matching, latent and
        ``ipcw_t0_bins`` settings).
      first_error: ``[E]`` first-error times defining the error-free prefixes of the
        controls (default: ``t0``; differs when cases are given, e.g. injected errors).
      cells: precomputed :func:`matching_cells` (levels share them).
    """
    E, T = e.shape
    case_idx = np.flatnonzero(t0 >= 0)
    t0_c = t0[case_idx]
    n_c = case_idx.size
    first = t0 if first_error is None else first_error
    f = np.where(first >= 0, first, L)  # error-free prefix length
    obs, y = _case_basic(e, L, t0_c, case_idx, K)
    stratum, stratum_coarse = _ipcw_strata(
        contexts, ipcw_strata, case_idx, t0_c, options.ipcw_t0_bins
    )
    info = {"n_control_steps": int(np.minimum(f, L).sum()), "n_strata": stratum_coarse.size}
    if estimator == "matched":
        if cells is None:
            cells = matching_cells(contexts, match_on, E, T, options.time_bin_width)
        case_cell = cells[case_idx, t0_c] if n_c else np.zeros(0, dtype=np.int64)
        if "latent" in match_on:  # nearest neighbours within the exact cells
            r, has = _latent_rates(e, L, f, cells, latent, case_idx, t0_c, case_cell, K, options)
            ctrl = _fixed_controls(case_cell, obs, y, has, r, K, int(np.unique(case_cell).size))
        else:  # every control of the case's cell
            excl = options.exclude_own_episode
            ctrl = _matched_controls(e, L, f, cells, case_idx, case_cell, obs, y, K, excl)
        info["n_cells"] = ctrl.n_cells
    else:  # one row per episode, in order
        rows = _run_controls(e, L, np.arange(E), np.zeros(E, np.int64), f, K)
        ctrl = _Controls("simple", np.zeros(n_c, np.int64), None, None, rows, np.array([0, E]))
    order, groups = _case_groups(stratum, ctrl.case_cell, ctrl.mode)
    cols = [np.ones((n_c, 1)), obs, y, *(ctrl.extra or ())]
    case_cols = np.concatenate([np.asarray(c, dtype=np.float64) for c in cols], axis=1)
    info["n_case_groups"] = groups["group_stratum"].size
    return PreparedLevel(
        mode=ctrl.mode,
        K=K,
        n_episodes=E,
        n_cases=n_c,
        case_episode=case_idx[order],
        case_cols=case_cols[order],
        stratum_coarse=stratum_coarse,
        **groups,
        ctrl_episode=ctrl.episode,
        ctrl_cols=ctrl.cols,
        ctrl_bounds=ctrl.bounds,
        info=info,
    )


def _ipcw_strata(contexts, keys, case_idx, t0_c, t0_bins) -> tuple[np.ndarray, np.ndarray]:
    """IPCW stratum of each case ``[n_c]`` (evaluated at t0) and the coarse stratum of
    each stratum ``[S]``; ``keys`` None = IPCW off (one stratum).

    Fine strata use every key; coarse strata drop "t0". A fine stratum without an
    observed case at lag k hands its weight to the covered fine strata of its coarse
    stratum (collapsing t0 bins), so positivity gaps in t0 do not shift weight between
    categories.
    """
    n_c = case_idx.size
    if keys is not None and n_c:
        coarse = _combine_keys(
            [_at(contexts[key], case_idx, t0_c) for key in keys if key != "t0"], n_c
        )
        t0b = _t0_bins(t0_c, t0_bins) if "t0" in keys else np.zeros(n_c, np.int64)
        stratum = _combine_keys([coarse, t0b], n_c)
    else:
        coarse = stratum = np.zeros(n_c, dtype=np.int64)
    stratum_coarse = np.zeros(int(stratum.max()) + 1 if n_c else 0, dtype=np.int64)
    stratum_coarse[stratum] = coarse
    return stratum, stratum_coarse


class _Controls(NamedTuple):
    """The control side of a level: ``mode`` (``"simple"`` one row per episode,
    ``"pooled"`` rows grouped by cell, ``"fixed"`` per-case rates fixed before the
    bootstrap), the matching cell of each case ``[n_c]``, the fixed-mode case columns
    (``obs * m, y * m, obs * m * r``, each ``[n_c, K]``) and the control rows
    (``episode [n_r]`` or None, ``cols [n_r, 2K]``, ``bounds [n_cells + 1]``)."""

    mode: str
    case_cell: np.ndarray
    extra: tuple | None
    episode: np.ndarray | None
    cols: np.ndarray
    bounds: np.ndarray
    n_cells: int = 0


def _fixed_controls(case_cell, obs, y, has, r, K, n_cells: int = 0) -> _Controls:
    """Controls reduced to a rate ``r [n_c, K]`` per case (``has``: it has controls)."""
    extra = (obs & has, y & has, np.where(obs & has, r, 0.0))
    empty = np.zeros(0, dtype=np.int64)
    return _Controls(
        "fixed", case_cell, extra, empty, np.zeros((0, 2 * K)), np.zeros(1, np.int64), n_cells
    )


def _matched_controls(e, L, f, cell, case_idx, case_cell, obs, y, K, exclude_own) -> _Controls:
    """Matched controls pooled per cell; with ``exclude_own``, each case's rate from
    its cell's controls outside its own episode (fixed mode)."""
    row_ep, row_cell, rcols, case_cell, n_cells, uniq = _pooled_control_rows(
        e, L, f, cell, case_cell, K
    )
    if not exclude_own:
        order = np.argsort(row_cell, kind="stable")
        bounds = np.searchsorted(row_cell[order], np.arange(n_cells + 1))
        return _Controls(
            "pooled", case_cell, None, row_ep[order], rcols[order], bounds, int(n_cells)
        )
    tot = np.zeros((n_cells, 2 * K))
    for j in range(2 * K):
        tot[:, j] = np.bincount(row_cell, weights=rcols[:, j], minlength=n_cells)
    own = np.zeros((case_idx.size, 2 * K))
    ckey = case_idx.astype(np.int64) * n_cells + case_cell
    pos = np.searchsorted(uniq, ckey)
    hit = (pos < uniq.size) & (uniq[np.minimum(pos, uniq.size - 1)] == ckey)
    own[hit] = rcols[pos[hit]]
    cnt = tot[case_cell, :K] - own[:, :K]
    err = tot[case_cell, K:] - own[:, K:]
    has = cnt > 0
    r = np.where(has, err / np.maximum(cnt, 1), 0.0)
    return _fixed_controls(case_cell, obs, y, has, r, K, int(n_cells))


def _case_groups(stratum: np.ndarray, case_cell: np.ndarray, mode: str) -> tuple[np.ndarray, dict]:
    """Cases grouped by (stratum, cell), sorted by stratum then cell: ``(order [n_c]``
    sorting the cases, the :class:`PreparedLevel` fields ``group_bounds [G + 1]``,
    ``group_stratum [G]``, ``group_cell [G]`` and ``stratum_starts [S]``)."""
    n_c = stratum.size
    gcell = case_cell if mode == "pooled" else np.zeros(n_c, np.int64)
    gkey = stratum * (int(gcell.max(initial=0)) + 1) + gcell
    order = np.lexsort((gcell, stratum))
    # keys are >= 0, so prepending -1 makes the first case start a group (no case: none)
    gstart = np.flatnonzero(np.diff(gkey[order], prepend=-1))
    group_stratum = stratum[order][gstart]
    return order, dict(
        group_bounds=np.r_[gstart, n_c].astype(np.int64),
        group_stratum=group_stratum,
        group_cell=gcell[order][gstart],
        stratum_starts=np.flatnonzero(np.diff(group_stratum, prepend=-1)),
    )


# OpenBLAS runs a GEMM on one thread when m*n*k is below about 2**18; the grouped
# sums are cut into products that small. Many small multi-threaded products are
# 10-50x slower on a busy CPU (threads wait for each other), and one large product
# per group buys nothing here: the work is memory-bound.
_SINGLE_THREAD_MNK = 200_000


def _grouped_sums(W: np.ndarray, episode, bounds: np.ndarray, cols: np.ndarray):
    """``out[r, g] = sum_{rows in group g} W[r, episode[row]] * cols[row]``: ``[r, G, C]``.

    ``episode=None`` means row ``i`` is episode ``i`` (no gather).
    """
    r = W.shape[0]
    G = bounds.size - 1
    C = cols.shape[1]
    out = np.zeros((r, G, C), dtype=np.float64)
    if cols.shape[0] == 0:
        return out
    # integer weights (uint8 counts) are gathered small and converted chunk by chunk
    Wsel = W if episode is None else W[:, episode]
    fdt = cols.dtype
    conv = Wsel.dtype != fdt
    step = max(16, _SINGLE_THREAD_MNK // max(1, r * C))
    acc = np.empty((r, C), dtype=fdt)
    for g in range(G):
        a, b = int(bounds[g]), int(bounds[g + 1])
        acc[:] = 0
        for s in range(a, b, step):
            e = min(s + step, b)
            A = Wsel[:, s:e]
            acc += (A.astype(fdt) if conv else A) @ cols[s:e]
        out[:, g, :] = acc
    return out


def _div(num, den):
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def estimate_rates(prep: PreparedLevel, W: np.ndarray, counts: bool = True) -> dict:
    """Case and control rates and EPR for a block of episode-weight rows ``W [r, E]``:
    float64 ones for the point estimate, bootstrap counts otherwise (float32, or uint8
    counts summed in float32); ``counts=False`` (the bootstrap) leaves ``n_ctrl`` NaN.

    Returns:
      dict of ``[r, K]`` arrays: ``q`` (case probability, IPCW if on), ``p_ctrl``
      (control probability), ``epr``, ``q_matched`` (case probability over the
      cases in the EPR comparison: ``epr = q_matched - p_ctrl``), ``n_case``
      (cases observed at the lag), ``n_case_errors`` (those with an error there,
      unweighted), ``n_epr`` (cases in the EPR comparison), ``n_ctrl`` (control steps
      or matched-control weight), ``ipcw_coverage`` (share of cases in strata that
      can be reweighted).
    """
    K = prep.K
    dtype = np.float64 if W.dtype == np.float64 else np.float32
    case = _grouped_sums(W, prep.case_episode, prep.group_bounds, prep.cols("case", dtype))
    out, omega_s = _ipcw_rates(prep, case)
    omega_G = omega_s[:, prep.group_stratum, :]  # [r, G, K]
    # control rows summed per cell (simple: one cell of every episode; fixed: no rows)
    ctrl = _grouped_sums(W, prep.ctrl_episode, prep.ctrl_bounds, prep.cols("ctrl", dtype))
    M_G, Y_G = case[:, :, 1 : 1 + K], case[:, :, 1 + K : 1 + 2 * K]
    if prep.mode == "simple":
        p = _div(ctrl[:, 0, K:], ctrl[:, 0, :K])
        case_m, n_epr, n_ctrl = out["q"], out["n_case"], ctrl[:, 0, :K]
    elif prep.mode == "pooled":
        C_cell = ctrl[:, :, :K]
        R_G = _div(ctrl[:, :, K:], C_cell)[:, prep.group_cell, :]  # [r, G, K]
        defined = np.isfinite(R_G) & (omega_G > 0)
        wM = np.where(defined, omega_G * M_G, 0.0)
        den_m = wM.sum(1)
        case_m = _div(np.where(defined, omega_G * Y_G, 0.0).sum(1), den_m)
        p = _div(np.where(defined, wM * np.nan_to_num(R_G), 0.0).sum(1), den_m)
        n_epr = np.where(defined, M_G, 0.0).sum(1)
        if counts:  # control steps of the cells that serve at least one case, each once
            used = np.zeros(C_cell.shape)
            np.add.at(used, (slice(None), prep.group_cell), defined.astype(np.float64))
            n_ctrl = (C_cell * (used > 0)).sum(1)
        else:
            n_ctrl = np.full(n_epr.shape, np.nan)
    else:  # fixed control rates: case columns obs*m, y*m, obs*m*r
        A_G, B_G, D_G = (case[:, :, 1 + j * K : 1 + (j + 1) * K] for j in (2, 3, 4))
        den_m = (omega_G * A_G).sum(1)
        case_m = _div((omega_G * B_G).sum(1), den_m)
        p = _div((omega_G * D_G).sum(1), den_m)
        n_epr = n_ctrl = A_G.sum(1)
    out.update(p_ctrl=p, epr=case_m - p, q_matched=case_m, n_epr=n_epr, n_ctrl=n_ctrl)
    return out


def _ipcw_rates(prep: PreparedLevel, case: np.ndarray) -> tuple[dict, np.ndarray]:
    """The IPCW case probability of grouped case sums ``case [r, G, C]``: ``({q,
    n_case, n_case_errors, ipcw_coverage}: [r, K] each, stratum weights [r, S, K])``."""
    K, r = prep.K, case.shape[0]
    if case.shape[1]:  # the groups' sums per stratum
        per_s = np.add.reduceat(case, prep.stratum_starts, axis=1)
    else:
        per_s = np.zeros((r, 0, case.shape[2]))
    N_s, M_s, Y_s = per_s[:, :, 0], per_s[:, :, 1 : 1 + K], per_s[:, :, 1 + K : 1 + 2 * K]
    ok_s = M_s > 0
    # collapse uncovered fine strata into their coarse stratum
    n_coarse = int(prep.stratum_coarse.max()) + 1 if prep.stratum_coarse.size else 0
    onehot = np.eye(n_coarse)[prep.stratum_coarse]
    N_cov = np.einsum("rsk,sc->rck", N_s[:, :, None] * ok_s, onehot)  # [r, C, K]
    N_c = N_s @ onehot  # [r, C]
    scale = _div(np.broadcast_to(N_c[:, :, None], N_cov.shape), N_cov)
    scale_s = np.nan_to_num(scale)[:, prep.stratum_coarse, :]
    omega_s = np.where(ok_s, N_s[:, :, None] / np.where(ok_s, M_s, 1.0), 0.0) * scale_s
    n_tot = N_s.sum(1)[:, None]
    coverage = _div((N_c[:, :, None] * (N_cov > 0)).sum(1), np.broadcast_to(n_tot, (r, K)))
    out = {
        "q": _div((omega_s * Y_s).sum(1), (omega_s * M_s).sum(1)),
        "n_case": M_s.sum(1),
        "n_case_errors": Y_s.sum(1),
        "ipcw_coverage": coverage,
    }
    return out, omega_s
