"""The array path and the step-table path give identical numbers.

The main job computes its published EPR / PAC from padded rollout arrays with
``metrics_from_arrays``; anyone re-running the metrics on its step log
(``metrics_from_steps`` / ``metrics_from_log``) must get the same point estimates
and CIs (same options, same seed), to the last bit.
"""

import json

import numpy as np
import pytest

from recapa_jax.metrics import (
    EpisodeTable,
    MetricsOptions,
    group_metrics,
    injected_case_times_from_arrays,
    metrics_from_arrays,
    metrics_from_log,
    metrics_from_steps,
    simulate_markov_errors,
)


def rollout(seed=0, N=300, T=48, constant_subgoal=False):
    """Padded arrays as a vectorised rollout logs them: ``[N, T]`` with garbage on padding."""
    rng = np.random.default_rng(seed)
    L = rng.integers(6, T - 4, N)  # T is the env's max_steps: longer than every episode
    valid = np.arange(T)[None, :] < L[:, None]
    ea, _ = simulate_markov_errors(N, T, 0.55, 0.06, lengths=L, seed=seed + 1)
    es, _ = simulate_markov_errors(N, T, 0.45, 0.03, lengths=L, seed=seed + 2)
    horizon = rng.integers(1, 5, N)
    family = rng.integers(0, 6, (N, 4))  # family of each clause; the category is family[:, 0]
    if constant_subgoal:
        subgoal = np.repeat(rng.integers(0, 3, N)[:, None], T, axis=1)
    else:
        subgoal = np.minimum(np.arange(T)[None, :] * horizon[:, None] // L[:, None], 3)
    injected = (rng.random((N, T)) < 0.03) & valid
    ea = ea | injected  # an injection makes an action error
    # padding holds anything: the arrays path must ignore it
    junk = ~valid
    ea = np.where(junk, rng.random((N, T)) < 0.5, ea)
    subgoal = np.where(junk, 99, subgoal)
    return dict(
        ea=ea, es=es, L=L, valid=valid, horizon=horizon, family=family, subgoal=subgoal,
        injected=injected,
    )  # fmt: skip


def step_table(r):
    """Valid steps, episode-major, as ``recapa_jax.summaries.step_table`` writes them."""
    valid = r["valid"]
    N, T = valid.shape
    ep = np.broadcast_to(np.arange(N)[:, None], (N, T))
    st = np.broadcast_to(np.arange(T)[None, :], (N, T))
    return {
        "episode": ep[valid],
        "step": st[valid],
        "error_action": r["ea"][valid].astype(np.int64),
        "error_subgoal": r["es"][valid].astype(np.int64),
        "subgoal_id": r["subgoal"][valid],
        "horizon": np.broadcast_to(r["horizon"][:, None], (N, T))[valid],
        "family": np.broadcast_to(r["family"][:, :1], (N, T))[valid],
        "injected": r["injected"][valid],
    }


def numbers(res):
    """Every reported number of a result (settings and notes excluded)."""
    d = res.to_dict()
    for lvl in d.values():
        lvl.pop("settings")
        lvl.pop("notes")
    return d


def assert_identical(a, b):
    assert json.dumps(numbers(a), sort_keys=True) == json.dumps(numbers(b), sort_keys=True)
    for lvl in a.levels:
        for key, rep in a[lvl].replicates.items():
            np.testing.assert_array_equal(rep, b[lvl].replicates[key], err_msg=f"{lvl} {key}")


OPTS = MetricsOptions(k=8, n_resamples=150, seed=7, warn=False)


@pytest.mark.parametrize("constant_subgoal", [False, True])
@pytest.mark.parametrize("estimator", ["matched", "simple"])
def test_arrays_and_steps_give_identical_numbers(constant_subgoal, estimator):
    r = rollout(constant_subgoal=constant_subgoal)
    opts = OPTS.replace(estimator=estimator)
    arrays = metrics_from_arrays(
        {"action": r["ea"], "subgoal": r["es"]},
        r["L"],
        subgoal=r["subgoal"],
        horizon=r["horizon"],
        category=r["family"][:, 0],
        options=opts,
    )
    steps = metrics_from_steps(step_table(r), options=opts)
    assert_identical(arrays, steps)
    lvl = arrays["action"]
    assert lvl.settings["match_on"] == (
        [] if estimator == "simple" else steps["action"].settings["match_on"]
    )
    # the comparison is not vacuous: cases, defined EPR and PAC, real intervals
    assert lvl.n_cases > 100 and lvl.epr[1].defined and lvl.pac_ratio[3].defined
    assert lvl.epr[1].ci[0] < lvl.epr[1].value < lvl.epr[1].ci[1]


def test_injected_case_times_arrays_and_steps(tmp_path):
    r = rollout(seed=3)
    t0, excluded = injected_case_times_from_arrays(r["ea"], r["injected"], r["L"])
    # by hand: the first injected error step, if no natural error came before it
    for i in range(len(t0)):
        inj = np.flatnonzero(r["injected"][i, : r["L"][i]] & r["ea"][i, : r["L"][i]])
        err = np.flatnonzero(r["ea"][i, : r["L"][i]])
        expect = inj[0] if inj.size and err[0] == inj[0] else -1
        assert t0[i] == expect
    assert excluded == int((r["injected"].any(1) & (t0 < 0)).sum()) > 0
    arrays = metrics_from_arrays(
        {"action": r["ea"], "subgoal": r["es"]},
        r["L"],
        subgoal=r["subgoal"],
        horizon=r["horizon"],
        category=r["family"][:, 0],
        case_times={"action": t0},
        options=OPTS,
    )
    table = step_table(r)
    steps = metrics_from_steps(table, cases="injected", options=OPTS, levels=("action",))
    assert numbers(arrays)["action"] == numbers(steps)["action"]
    # the same through a JSONL file (the main job's steps_*.jsonl)
    path = tmp_path / "steps.jsonl"
    with open(path, "w") as fh:
        for row in zip(*[np.asarray(v).tolist() for v in table.values()], strict=True):
            fh.write(json.dumps(dict(zip(table, row, strict=True))) + "\n")
    logged = metrics_from_log(path, cases="injected", options=OPTS, levels=("action",))
    assert numbers(logged)["action"] == numbers(arrays)["action"]


def test_padding_and_lags_beyond_the_longest_episode():
    # arrays padded far beyond the longest episode: the same numbers as tightly padded ones
    r = rollout(seed=5, N=120)
    L = r["L"]
    wide = {k: np.pad(r[k], ((0, 0), (0, 40))) for k in ("ea", "es")}
    tight = {k: r[k][:, : L.max()] for k in ("ea", "es")}
    opts = OPTS.replace(k=(1, 2, 3, 500), estimator="simple")
    a = metrics_from_arrays({"action": wide["ea"]}, L, options=opts)
    b = metrics_from_arrays({"action": tight["ea"]}, L, options=opts)
    assert numbers(a) == numbers(b)
    lvl = a["action"]
    assert not lvl.epr[500].defined and "ends before t0+500" in lvl.epr[500].reason
    assert lvl.replicates["epr"].shape == (150, 3)  # no column for a lag nobody can show


@pytest.mark.parametrize("by", ["horizon", "length"])
def test_groups_of_padded_arrays_equal_groups_of_the_step_table(by):
    r = rollout(seed=3, constant_subgoal=by == "length")
    table = EpisodeTable.from_arrays(
        {"action": r["ea"], "subgoal": r["es"]},
        r["L"],
        injected=r["injected"],
        subgoal=r["subgoal"],
        horizon=r["horizon"],
        category=r["family"][:, 0],
    )
    assert not table.errors["action"][~r["valid"]].any()  # padding masked
    grouped = {}
    for name, src in (("arrays", table), ("steps", step_table(r))):
        g = group_metrics(src, by=by, cases="injected", options=OPTS)
        grouped[name] = json.dumps(g.to_dict(), sort_keys=True)
    assert grouped["arrays"] == grouped["steps"]
