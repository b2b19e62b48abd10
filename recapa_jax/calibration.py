"""Fitting the correction's numbers on a calibration split, to an explicit target.

:func:`calibrate` scores every step of expert episodes disjoint from training and
evaluation as each tier scores it at inference (:func:`step_scores`) and fits each tier by
an exhaustive search over a grid of the scores' own quantiles, on the rollout's own rule
(:func:`simulate`: the jitted :func:`recapa_jax.inference.correction.correct`, vmapped over
steps and settings):

- **action tier** (threshold, relaxation step, gate, margin): maximise corrected steps
  (top-1 wrong, choice right) minus broken ones (top-1 right, choice wrong) subject to
  *broken <= target x (steps whose top-1 is right)*;
- **trajectory tier** (gate, margin; the absolute threshold stays -inf): fitted after the
  action tier, over all K candidates against its choice, as it acts at evaluation;
- **subgoal tier** (threshold, margin, confirmation steps): the belief simulated along each
  episode with *no* completion markers (the worst case); minimise the steps whose belief
  lags the true subgoal subject to *premature steps <= target x steps*.

A setting beats leaving the policy alone only if its net gain is significant,
``fixes - breaks >= 2 sqrt(fixes + breaks)`` (a one-sided sign test at about 2 standard
errors), so a grid search over noise does not turn a tier on; otherwise the tier never
overrides (gate 0, or threshold -inf for the subgoal tier). The report gives, per tier, the
fitted numbers, the grid size and the fixes / breaks / overrides (or lag / premature).

Expert windows without markers are not what the subgoal tier meets at inference, so
:func:`fit_switch_on_rollouts` checks the fitted switch on the policy's own rollouts of
the calibration tasks under each regime's perturbation: it is kept only if its similarity
switches catch a lagging belief up significantly more often than they run ahead, within
the target (under exact markers every similarity switch is premature, so it turns off)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax.data.windows import all_anchors, batch_from_anchors
from recapa_jax.inference import correction as corr
from recapa_jax.inference.correction import CorrectionConfig
from recapa_jax.inference.policy import window_trajectory_scores
from recapa_jax.models import recapa as rm

NEVER = 0.0  # a gate that never opens (p_top1 < 0 is false)


# ---- per-step scores on expert episodes -------------------------------------------------
def step_scores(
    params, model, episodes, cc: CorrectionConfig, chunk: int = 256, with_state: bool = False
) -> dict:
    """Every calibration step scored as the tiers score it at inference.

    The windows are the expert's, the subgoal the true one (exact markers). Returns NumPy
    arrays over the M valid steps: ``cands [M, K]`` (top-K by logit), ``logits [M, K]``
    (theirs), ``p_top1 [M]``, ``sim [M, K]`` (action tier: ``cc.action_score``'s score),
    ``traj [M, K]`` (trajectory tier; zeros without the level), ``expert [M]`` (the
    episodes' actions), ``sub_sims [M, S]`` (subgoal tier, the window ending at t with a_t
    unknown in the model's ``subgoal_window_mode``), ``subgoal [M]``, ``num_subgoals
    [M]``, ``episode [M]``, ``step [M]``; with ``with_state`` also what the action head
    reads (:func:`recapa_jax.models.recapa.policy_state`: ``feature``, ``prompt_pooled``,
    ``goal_pooled`` [M, d]).
    """
    m = rm.as_model(model)
    eps = jax.tree.map(jnp.asarray, episodes)
    ep_all, t_all = all_anchors(eps)
    mem = None if m.config.memory == "none" else rm.episode_memory(params, m, eps)
    run = jax.jit(partial(anchor_scores, m, cc, with_state))
    parts = []
    for i in range(0, len(ep_all), chunk):
        e_c, t_c = ep_all[i : i + chunk], t_all[i : i + chunk]
        pad = chunk - len(e_c)
        e_c, t_c = (jnp.asarray(np.pad(x, (0, pad))) for x in (e_c, t_c))
        res = run(params, eps, e_c, t_c, mem)
        parts.append({key: np.asarray(v)[: chunk - pad] for key, v in res.items()})
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    out["episode"], out["step"] = ep_all, t_all
    out["subgoal"] = np.asarray(episodes.subgoal_index)[ep_all, t_all]
    out["num_subgoals"] = np.asarray(episodes.num_subgoals)[ep_all]
    if "sub_sims" not in out:
        out["sub_sims"] = np.zeros((len(ep_all), np.asarray(episodes.subgoal_tokens).shape[1]))
    return out


def anchor_scores(m, cc: CorrectionConfig, with_state: bool, params, eps, ep, t, mem) -> dict:
    """:func:`step_scores` of the steps (``ep``, ``t``) [B] of ``eps`` (jitted)."""
    cfg = m.config
    k = min(cc.top_k, cfg.num_actions)
    b = batch_from_anchors(jax.random.PRNGKey(0), eps, ep, t, cfg, 0, None)
    rows = jnp.arange(ep.shape[0])
    goal = b.subgoal_tokens[rows, b.subgoal_index]
    h = None if mem is None else mem[ep, t]
    state = rm.policy_state(params, m, b.action, b.prompt_tokens, goal, h)
    logits = rm.head_logits(params, m, *state)
    top_l, cands = jax.lax.top_k(logits, k)
    p_top1 = jax.nn.softmax(logits, -1)[rows, cands[:, 0]]
    text = rm.subgoal_text_embeddings(params, m, b.subgoal_tokens)  # [B, S, d]
    zeros = jnp.zeros((ep.shape[0], k))  # the score of a tier the model cannot run
    out = dict(cands=cands, logits=top_l, p_top1=p_top1, expert=b.label, sim=zeros, traj=zeros)
    if with_state:
        out.update(zip(("feature", "prompt_pooled", "goal_pooled"), state, strict=True))
    if cc.action_score == "forward":  # as the policy scores them (inference.policy)
        out["sim"] = rm.forward_progress(params, m, *state, cands, top_l)
    elif ("action", "subgoal") in cfg.prediction_pairs:
        z_hat = rm.predict_subgoal(params, m, b.action, cands, b.prompt_tokens)  # [B, K, d]
        out["sim"] = jnp.einsum("bkd,bd->bk", z_hat, text[rows, b.subgoal_index])
    if "trajectory" in cfg.hpcc_levels:
        nu, nu_w = rm.prompt_tokens(params, m, b.prompt_tokens)
        out["traj"] = window_trajectory_scores(
            params, m, b.trajectory, cands, nu, nu_w, cc, b.prompt_tokens
        )
    if "subgoal" in cfg.hpcc_levels:
        sub = b.subgoal
        if cfg.subgoal_window_mode == "current":
            sub = rm.mask_last_action(sub, cfg.unknown_action)
        z_s = rm.subgoal_representation(params, m, sub, b.prompt_tokens)
        out["sub_sims"] = jnp.einsum("bd,bsd->bs", z_s, text)
    return out


# ---- the rule, vectorised over steps and settings ---------------------------------------
def simulate(s: dict, cc: CorrectionConfig, **grid) -> np.ndarray:
    """The choice index [G, M] of :func:`recapa_jax.inference.correction.correct` (what
    the rollout runs) at the M steps of ``s`` (:func:`step_scores`: ``sim``, ``traj``,
    ``p_top1``; ``logits``, read by the combined fallback, zeros if absent) for G
    settings: ``cc``'s numbers and tier switches with the fields in ``grid`` ([G] or
    [G, 1] each) replaced."""
    kn = cc.knobs()
    kn = kn.replace(**{f: jnp.asarray(v, getattr(kn, f).dtype).ravel() for f, v in grid.items()})
    g = max([1, *(np.size(v) for v in grid.values())])
    kn = jax.tree.map(lambda x: jnp.broadcast_to(x, (g,)), kn)
    x = [s["sim"], s["traj"], s.get("logits", np.zeros_like(s["sim"])), s["p_top1"]]
    x = [jnp.asarray(v, jnp.float32) for v in x]

    def one(kn):
        def step(*x):
            return corr.correct(*x, kn, cc, kn.use_action_tier, kn.use_trajectory_tier)[0]

        return jax.vmap(step)(*x)

    return np.asarray(jax.jit(lambda kn: jax.lax.map(one, kn, batch_size=64))(kn))


def action_choice(sim, p_top1, threshold, relax, retries: int, gate, margin) -> np.ndarray:
    """The action tier's choice index [G, M] (:func:`simulate` with that tier alone).

    sim [M, K], p_top1 [M]; threshold, relax, gate, margin [G, 1] each.
    """
    s = {"sim": sim, "traj": np.zeros_like(sim), "p_top1": p_top1}
    cc = CorrectionConfig(retries=retries).tiers("action")
    return simulate(
        s, cc, action_threshold=threshold, relax_step=relax, action_gate=gate, action_margin=margin
    )


def ledger(choice, cands, expert, ref=0, acceptable=None) -> dict:
    """Counts of one rule over calibration steps: choice [..., M] indices into cands [M, K],
    its overrides, fixes and breaks relative to the choice it overrides (``ref`` [M],
    default the top-1). A candidate is right when it is the expert's action [M], or, with
    ``acceptable`` [M, K] (the oracle's verdict on each candidate), when it is accepted."""
    cands, expert, choice = np.asarray(cands), np.asarray(expert), np.asarray(choice)
    rows = np.arange(cands.shape[0])
    right = cands == expert[:, None] if acceptable is None else np.asarray(acceptable, bool)
    ref_ok = right[rows, ref]
    ok = right[rows[None], choice]  # [G, M]
    over = choice != ref
    return {
        "overrides": over.sum(-1),
        "fixes": (over & ~ref_ok & ok).sum(-1),
        "breaks": (over & ref_ok & ~ok).sum(-1),
        "correct_top1": int(right[:, 0].sum()),
        "steps": int(len(cands)),
    }


def simulate_beliefs(sub_sims, episode, num_subgoals, threshold, margin, confirm, reversible):
    """The subgoal tier's belief along each episode with no completion markers.

    sub_sims [M, S] (steps of an episode contiguous and in order), episode [M],
    num_subgoals [M]; threshold, margin, confirm [G]. Returns belief [G, M].
    """
    thr = np.asarray(threshold, float)[:, None]
    mg = np.asarray(margin, float)[:, None]
    cf = np.asarray(confirm, int)[:, None]
    g = thr.shape[0]
    episode = np.asarray(episode)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, len(episode)])
    out = np.zeros((g, len(episode)), int)
    n_ep = len(starts)
    cur = np.zeros((g, n_ep), int)
    count = np.zeros((g, n_ep), int)
    last = np.asarray(num_subgoals)[starts][None, :] - 1
    cols = np.arange(n_ep)
    for t in range(int(lengths.max())):
        alive = t < lengths
        idx = np.where(alive, starts + t, starts)
        sims = np.asarray(sub_sims)[idx]  # [E, S]
        s_cur = sims[cols[None, :], cur]
        nxt = np.minimum(cur + 1, last)
        prv = np.maximum(cur - 1, 0)
        s_nxt = sims[cols[None, :], nxt]
        s_prv = sims[cols[None, :], prv]
        fwd = (cur < last) & (s_cur < thr) & (s_nxt > s_cur + mg)
        back = (cur > 0) & (s_prv > s_cur + mg) if reversible else np.zeros_like(fwd)
        count = np.where(fwd, np.maximum(count, 0) + 1, np.where(back, np.minimum(count, 0) - 1, 0))
        go_f = fwd & (count >= cf)
        go_b = back & (-count >= cf)
        cur = np.where(alive[None], np.where(go_f, nxt, np.where(go_b, prv, cur)), cur)
        count = np.where(go_f | go_b, 0, count)
        out[:, idx[alive]] = cur[:, alive]
    return out


# ---- fitting ----------------------------------------------------------------------------
def _quantiles(x, qs):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return [float(np.quantile(x, q)) for q in qs] if x.size else [0.0]


def significant(fixes, breaks, z: float = 2.0):
    """Net gain at least ``z`` standard errors of a sign test: fixes - breaks >= z sqrt(n)."""
    fixes, breaks = np.asarray(fixes, float), np.asarray(breaks, float)
    return (fixes - breaks > 0) & (fixes - breaks >= z * np.sqrt(fixes + breaks))


def _best(fixes, breaks, budget, overrides):
    """Index of the best feasible, significant setting (max net, then fewest overrides),
    or None."""
    ok = (breaks <= budget) & significant(fixes, breaks)
    if not ok.any():
        return None
    key = np.where(ok, (fixes - breaks) * 1_000_000 - overrides, -np.inf)
    return int(np.argmax(key))


def _fitted(grid, names, led: dict, budget, never: dict, **fixed) -> tuple[dict, dict]:
    """The best setting of ``grid`` [G, len(names)] by :func:`_best` on the ledger ``led``
    as {name: value, **fixed} and its counts; ``never`` and no counts when none qualifies."""
    i = _best(led["fixes"], led["breaks"], budget, led["overrides"])
    if i is None:
        return never, dict(overrides=0, fixes=0, breaks=0)
    counts = {k: int(led[k][i]) for k in ("overrides", "fixes", "breaks")}
    return {**dict(zip(names, grid[i], strict=True)), **fixed}, counts


def fit_action_tier(s: dict, cc: CorrectionConfig, target: float) -> tuple[dict, dict]:
    sim = s["sim"]
    std = float(np.std(sim)) or 1.0
    thr = sorted(set(_quantiles(sim[:, 0], [0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5])))
    relax = [0.0, 0.25 * std, 0.5 * std, 1.0 * std]
    gains = (sim[:, 1:] - sim[:, :1]).ravel()
    margins = [-math.inf, 0.0, *_quantiles(gains[gains > 0], [0.5, 0.75, 0.9])]
    gates = [0.3, 0.5, 0.7, 0.9, math.inf]
    grid = np.array(list(itertools.product(thr, relax, gates, margins)), float)  # [G, 4]
    names = ("action_threshold", "relax_step", "action_gate", "action_margin")
    choice = simulate(s, cc.tiers("action"), **dict(zip(names, grid.T, strict=True)))
    led = ledger(choice, s["cands"], s.get("expert"), acceptable=s.get("acceptable"))
    budget = target * led["correct_top1"]
    fitted, report = _fitted(grid, names, led, budget, dict(action_gate=NEVER))
    report.update(
        grid=len(grid), correct_top1=led["correct_top1"], steps=led["steps"], budget=budget
    )
    return fitted, report


def fit_trajectory_tier(s: dict, cc: CorrectionConfig, target: float) -> tuple[dict, dict]:
    """``cc``: the action tier it acts after (its fitted numbers; ``use_action_tier``
    False: against the top-1)."""
    cc = dataclasses.replace(cc, trajectory_threshold=-math.inf, trajectory_fallback="action_tier")
    ref = simulate(s, dataclasses.replace(cc, use_trajectory_tier=False))[0]  # [M]
    traj = s["traj"]
    gains = traj.max(-1) - traj[np.arange(len(ref)), ref]
    margins = [0.0, *_quantiles(gains[gains > 0], [0.25, 0.5, 0.75, 0.9, 0.95, 0.99])]
    gates = [0.3, 0.5, 0.7, 0.9, math.inf]
    grid = np.array(list(itertools.product(gates, margins)), float)  # [G, 2]
    names = ("trajectory_gate", "trajectory_margin")
    cc = dataclasses.replace(cc, use_trajectory_tier=True)
    choice = simulate(s, cc, **dict(zip(names, grid.T, strict=True)))
    led = ledger(choice, s["cands"], s["expert"], ref)
    # the relative rule: when the tier does not override, the action tier's choice stands
    budget, fixed = target * led["correct_top1"], dict(trajectory_threshold=-math.inf)
    fitted, report = _fitted(grid, names, led, budget, dict(trajectory_gate=NEVER), **fixed)
    fitted["trajectory_fallback"] = "action_tier"
    report.update(grid=len(grid), correct_top1=led["correct_top1"], steps=led["steps"])
    return fitted, report


def fit_subgoal_tier(s: dict, cc: CorrectionConfig, target: float) -> tuple[dict, dict]:
    sims, true = s["sub_sims"], s["subgoal"]
    thresholds = [0.2, 0.4, 0.6, 0.8, math.inf]
    margins = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5]
    confirms = [1, 2, 3]
    grid = np.array(list(itertools.product(thresholds, margins, confirms)), float)
    belief = simulate_beliefs(
        sims, s["episode"], s["num_subgoals"], grid[:, 0], grid[:, 1], grid[:, 2], cc.reversible
    )
    premature = (belief > true[None]).mean(-1)
    lag = (belief < true[None]).mean(-1)
    never_lag = float((true > 0).mean())  # lag when the belief never moves
    # steps a setting puts right (no longer lagging) against steps it puts early
    caught_up = (never_lag - lag) * len(true)
    early = premature * len(true)
    feasible = (premature <= target) & significant(caught_up, early)
    i = int(np.argmax(np.where(feasible, -lag, -np.inf)))
    if not feasible.any() or lag[i] >= never_lag:
        fitted = dict(switch_threshold=-math.inf)
        report = dict(lag=never_lag, premature=0.0)
    else:
        t_, m_, c_ = grid[i]
        fitted = dict(switch_threshold=t_, switch_margin=m_, switch_confirm=int(c_))
        report = dict(lag=float(lag[i]), premature=float(premature[i]))
    report.update(grid=len(grid), steps=int(len(true)), lag_without_switching=never_lag)
    return fitted, report


def _kept_on_rollouts(fixes: int, breaks: int, steps: int, target: float) -> dict:
    """The rollout checks' rule: keep when fixes significantly exceed breaks
    (:func:`significant`) and breaks are at most ``target x steps``."""
    budget = target * steps
    keep = bool(breaks <= budget and significant(fixes, breaks))
    return dict(steps=int(steps), budget=budget, kept=keep)


def fit_overrides_on_rollouts(ledger: dict, steps: int, target: float) -> tuple[bool, dict]:
    """Keep the fitted override tiers (action, trajectory) on the policy's own
    calibration rollouts? ``ledger``: the ``"all_tiers"`` entry of
    :func:`recapa_jax.summaries.override_ledger` of rollouts with the correction as it
    is evaluated; ``steps``: their valid steps. The expert calibration steps fit the
    thresholds; the policy's own states decide whether they hold (:func:`_kept_on_rollouts`).
    -> (keep, report with the counts, the budget and the verdict)."""
    fixes, breaks = int(ledger.get("fixes", 0)), int(ledger.get("breaks", 0))
    rule = _kept_on_rollouts(fixes, breaks, steps, target)
    report = dict(overrides=int(ledger.get("overrides", 0)), fixes=fixes, breaks=breaks, **rule)
    return rule["kept"], report


def fit_action_on_rollouts(logs, cc: CorrectionConfig, target: float) -> tuple[dict, dict]:
    """The action tier's numbers fitted on the policy's own rollouts (``logs``, the plain
    policy's on the calibration tasks) as on expert steps (:func:`fit_action_tier`), but
    at the states the tier will act on and judged by the oracle's verdict on each
    candidate (``extras``: ``candidates``, ``candidate_scores``, ``candidate_logits``,
    ``candidates_ok``, ``p_top1``). -> (fitted numbers, report)."""
    ex, valid = logs.extras, np.asarray(logs.valid)
    s = {
        "cands": np.asarray(ex["candidates"])[valid],
        "sim": np.asarray(ex["candidate_scores"])[valid],
        "logits": np.asarray(ex["candidate_logits"])[valid],
        "p_top1": np.asarray(ex["p_top1"])[valid],
        "acceptable": np.asarray(ex["candidates_ok"])[valid],
    }
    s["traj"] = np.zeros_like(s["sim"])
    return fit_action_tier(s, cc, target)


def fit_switch_on_rollouts(subgoal_ledger: dict, steps: int, target: float) -> tuple[bool, dict]:
    """Keep the fitted similarity switch on the policy's own calibration rollouts?

    ``subgoal_ledger``: the ``"subgoal"`` entry of
    :func:`recapa_jax.summaries.override_ledger` of rollouts with the subgoal tier alone
    (``similarity_switches``, ``caught_up``, ``premature``); ``steps``: their valid steps.
    Catching up counts as a fix, running ahead as a break (:func:`_kept_on_rollouts`).
    -> (keep, report with the counts, the budget and the verdict)."""
    fixes = int(subgoal_ledger.get("caught_up", 0))
    breaks = int(subgoal_ledger.get("premature", 0))
    rule = _kept_on_rollouts(fixes, breaks, steps, target)
    switches = int(subgoal_ledger.get("similarity_switches", 0))
    report = dict(switches=switches, caught_up=fixes, premature=breaks, **rule)
    return rule["kept"], report


def calibrate(
    params,
    model,
    episodes,
    cc: CorrectionConfig,
    target: float | None = None,
    action_states: dict | None = None,
) -> tuple[CorrectionConfig, dict]:
    """Fit every tier's numbers on calibration ``episodes`` (see the module docstring).

    ``action_states``: the policy's own states with the action tier's scores and the
    oracle's verdict per candidate (``sim``, ``cands``, ``logits``, ``p_top1``,
    ``acceptable``; :func:`recapa_jax.train.forward.fit_forward_head`'s held-out states):
    the action tier is then fitted there, against the oracle, instead of on the expert's
    steps. Returns (``cc`` with the fitted numbers, report {tier: fitted values and
    counts}).
    """
    target = cc.calibration_target if target is None else target
    s = step_scores(params, model, episodes, cc)
    fitted, report = {}, {"target": target, "steps": int(len(s["expert"]))}
    cfg = rm.as_model(model).config
    can_predict = ("action", "subgoal") in cfg.prediction_pairs or cc.action_score == "forward"
    if can_predict:
        on_policy = action_states is not None
        f, r = fit_action_tier(action_states if on_policy else s, cc, target)
        fitted.update(f)
        report["action"] = {**f, **r, "on": "policy states" if on_policy else "expert steps"}
    if "trajectory" in cfg.hpcc_levels:
        # after the action tier where the configured correction runs both, else alone
        both = cc.use_action_tier and cc.use_trajectory_tier and can_predict
        f, r = fit_trajectory_tier(
            s, dataclasses.replace(cc, **fitted, use_action_tier=both), target
        )
        fitted.update(f)
        report["trajectory"] = {**f, **r}
    if "subgoal" in cfg.hpcc_levels:
        f, r = fit_subgoal_tier(s, cc, target)
        fitted.update(f)
        report["subgoal"] = {**f, **r}
    return dataclasses.replace(cc, **fitted), report
