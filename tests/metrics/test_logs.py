"""Step logs: JSONL / CSV / dict of columns, column mapping, and malformed logs."""

import json

import numpy as np
import pytest

from recapa_jax.metrics import (
    error_propagation,
    metrics_from_episodes,
    metrics_from_log,
    metrics_from_steps,
    read_log,
    steps_to_episodes,
)
from recapa_jax.metrics.io.tables import injected_case_times


def rows_from_episodes(ea, es, L, *, family=None, horizon=None, subgoal=None, injected=None):
    out = []
    for i in range(ea.shape[0]):
        for t in range(L[i]):
            r = {
                "episode": f"ep{i}",
                "step": t,
                "error_action": int(ea[i, t]),
                "error_subgoal": bool(es[i, t]),
            }
            if family is not None:
                r["family"] = family[i]
            if horizon is not None:
                r["horizon"] = int(horizon[i])
            if subgoal is not None:
                r["subgoal_id"] = int(subgoal[i, t])
            if injected is not None:
                r["injected"] = bool(injected[i, t])
            out.append(r)
    return out


def episodes(seed=0, E=30, T=10):
    rng = np.random.default_rng(seed)
    L = rng.integers(4, T + 1, E)
    valid = np.arange(T)[None, :] < L[:, None]
    ea = (rng.random((E, T)) < 0.2) & valid
    es = (rng.random((E, T)) < 0.1) & valid
    fam = np.array(["pick", "heat", "cool"])[rng.integers(0, 3, E)]
    hor = rng.integers(1, 4, E)
    sub = np.minimum(np.arange(T)[None, :] // 4, hor[:, None] - 1)
    return ea, es, L, fam, hor, sub


def write_jsonl(path, rows):
    with open(path, "w") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")


def write_csv(path, rows, header=None):
    header = header or list(rows[0])
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join(str(r[h]) for h in header) + "\n")


def test_jsonl_and_csv_match_arrays(tmp_path):
    ea, es, L, fam, hor, sub = episodes()
    rows = rows_from_episodes(ea, es, L, family=fam, horizon=hor, subgoal=sub)
    write_jsonl(tmp_path / "log.jsonl", rows)
    write_csv(tmp_path / "log.csv", rows)
    tj = read_log(tmp_path / "log.jsonl")
    tc = read_log(tmp_path / "log.csv")
    for t in (tj, tc):
        np.testing.assert_array_equal(t.lengths, L)
        np.testing.assert_array_equal(t.errors["action"], ea)
        np.testing.assert_array_equal(t.errors["subgoal"], es)
        assert t.context["category"].shape == (30,)  # constant per episode
        assert t.context["subgoal"].shape == (30, 10)  # varies per step
        np.testing.assert_array_equal(t.context["horizon"], hor)
    opts = dict(k=3, n_resamples=50, warn=False)
    rj = metrics_from_log(tmp_path / "log.jsonl", **opts)
    rc = metrics_from_log(tmp_path / "log.csv", **opts)
    ra = error_propagation(ea, L, subgoal=sub, horizon=hor, category=fam, **opts)
    assert rj["action"].to_dict()["epr"] == ra.to_dict()["epr"]
    assert rc["action"].to_dict()["epr"] == ra.to_dict()["epr"]
    assert rj["action"].settings["estimator"] == "matched"
    assert rj["action"].settings["match_on"] == ["subgoal", "horizon", "category"]
    assert set(rj.levels) == {"action", "subgoal"}


def test_dict_of_arrays_interleaved_rows():
    # a vectorised rollout logs step-major: rows of episodes interleave
    ea, es, _, _, _, _ = episodes(1, E=4, T=5)
    L = np.full(4, 5)
    ep, st = np.meshgrid(np.arange(4), np.arange(5))  # step-major order
    table = {
        "episode": ep.ravel(),
        "step": st.ravel(),
        "error_action": ea[ep.ravel(), st.ravel()],
        "error_subgoal": es[ep.ravel(), st.ravel()],
    }
    t = steps_to_episodes(table)
    np.testing.assert_array_equal(t.errors["action"], ea)
    r = metrics_from_steps(table, k=2, n_resamples=0, warn=False)
    ref = error_propagation(ea, L, k=2, n_resamples=0, warn=False)
    assert r["action"].epr[1].value == ref.epr[1].value or (
        np.isnan(ref.epr[1].value) and np.isnan(r["action"].epr[1].value)
    )


def test_column_mapping_and_step_base(tmp_path):
    rows = [{"traj": "a", "t": t + 1, "fail": f, "sub_err": 0} for t, f in enumerate([0, 1, 1])]
    rows += [{"traj": "b", "t": t + 1, "fail": f, "sub_err": 0} for t, f in enumerate([0, 0])]
    write_csv(tmp_path / "x.csv", rows)
    cols = {"episode": "traj", "step": "t", "error_action": "fail", "error_subgoal": "sub_err"}
    t = read_log(tmp_path / "x.csv", columns=cols)  # steps start at 1: base detected
    np.testing.assert_array_equal(t.lengths, [2 + 1, 2])
    with pytest.raises(ValueError, match=r"'episode' \(episode\) not found; columns are \['traj'"):
        read_log(tmp_path / "x.csv")
    with pytest.raises(ValueError, match="'nope' \\(error_subgoal\\) not found"):
        read_log(tmp_path / "x.csv", columns={**cols, "error_subgoal": "nope"})
    with pytest.raises(ValueError, match="unknown logical column"):
        read_log(tmp_path / "x.csv", columns={"colour": "x"})
    r = read_log(tmp_path / "x.csv", columns={**cols, "error_subgoal": None}, levels=("action",))
    assert set(r.errors) == {"action"}


@pytest.mark.parametrize(
    "steps, episodes_, match",
    [
        ([0, 1, 1, 2], ["a"] * 4, "step 1 is duplicated"),
        ([0, 2, 1], ["a"] * 3, "out of order"),
        ([0, 1, 3], ["a"] * 3, "missing steps"),
        ([0, 1, 2, 3, 4], ["a", "a", "a", "b", "b"], "episode 'b' starts at step 3"),
        ([0, 1, 0, 2], ["a", "a", "b", "a"], None),  # interleaving is fine
    ],
)
def test_bad_step_sequences(steps, episodes_, match):
    n = len(steps)
    table = {"episode": episodes_, "step": steps, "error_action": [0] * n, "error_subgoal": [0] * n}
    if match is None:
        t = steps_to_episodes(table)
        np.testing.assert_array_equal(t.lengths, [3, 1])
    else:
        with pytest.raises(ValueError, match=match):
            steps_to_episodes(table)


def test_bad_values_name_the_line(tmp_path):
    rows = [
        {"episode": 0, "step": 0, "error_action": 0, "error_subgoal": 0},
        {"episode": 0, "step": 1, "error_action": 2, "error_subgoal": 0},
    ]
    write_jsonl(tmp_path / "v.jsonl", rows)
    with pytest.raises(ValueError, match="'error_action' at line 2 has value 2"):
        read_log(tmp_path / "v.jsonl")
    rows[1]["error_action"] = "maybe"
    write_csv(tmp_path / "v.csv", rows)
    with pytest.raises(ValueError, match="line 3 has value 'maybe'"):
        read_log(tmp_path / "v.csv")
    rows[1]["error_action"] = 1
    rows[1]["step"] = 1.5
    write_jsonl(tmp_path / "s.jsonl", rows)
    with pytest.raises(ValueError, match="expected an integer step"):
        read_log(tmp_path / "s.jsonl")


def test_malformed_files(tmp_path):
    (tmp_path / "empty.jsonl").write_text("\n\n")
    with pytest.raises(ValueError, match="no rows"):
        read_log(tmp_path / "empty.jsonl")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="empty"):
        read_log(tmp_path / "empty.csv")
    (tmp_path / "header.csv").write_text("episode,step,error_action,error_subgoal\n")
    with pytest.raises(ValueError, match="no rows"):
        read_log(tmp_path / "header.csv")
    (tmp_path / "bad.jsonl").write_text('{"episode": 0, "step": 0}\n{oops\n')
    with pytest.raises(ValueError, match="line 2 is not valid JSON"):
        read_log(tmp_path / "bad.jsonl")
    (tmp_path / "lack.jsonl").write_text(
        '{"episode": 0, "step": 0, "error_action": 0, "error_subgoal": 0}\n'
        '{"episode": 0, "step": 1, "error_action": 0}\n'
    )
    with pytest.raises(ValueError, match="line 2 lacks column 'error_subgoal'"):
        read_log(tmp_path / "lack.jsonl")
    (tmp_path / "ragged.csv").write_text("episode,step,error_action,error_subgoal\n0,0,1\n")
    with pytest.raises(ValueError, match="line 2 has 3 fields"):
        read_log(tmp_path / "ragged.csv")
    (tmp_path / "log.txt").write_text("x")
    with pytest.raises(ValueError, match="cannot tell the format"):
        read_log(tmp_path / "log.txt")
    with pytest.raises(FileNotFoundError):
        read_log(tmp_path / "missing.jsonl")


def test_horizon_must_be_constant_within_episode():
    table = {
        "episode": [0, 0],
        "step": [0, 1],
        "error_action": [0, 1],
        "error_subgoal": [0, 0],
        "horizon": [2, 3],
    }
    with pytest.raises(ValueError, match="horizon\\) changes within episode 0"):
        steps_to_episodes(table)


def test_log_without_errors_is_flagged():
    table = {
        "episode": [0, 0, 1],
        "step": [0, 1, 0],
        "error_action": [0, 0, 0],
        "error_subgoal": [0, 0, 0],
    }
    r = metrics_from_steps(table, k=2, n_resamples=10, warn=False)
    for lvl in ("action", "subgoal"):
        d = r[lvl].to_dict()
        assert d["n_cases"] == 0
        assert d["epr"]["1"]["value"] is None
        assert "no episode has an error" in d["epr"]["1"]["reason"]


def test_injected_cases():
    # ep0: injection at 2 (first error); ep1: natural error at 0 before the injection at 2
    ea = np.array([[0, 0, 1, 1], [1, 0, 1, 0], [0, 0, 0, 0]], dtype=bool)
    inj = np.zeros_like(ea)
    inj[0, 2] = inj[1, 2] = True
    L = np.array([4, 4, 4])
    rows = rows_from_episodes(ea, ea, L, injected=inj)
    table = {k: [r[k] for r in rows] for k in rows[0]}
    t = steps_to_episodes(table)
    t0, excluded = injected_case_times(t, "action")
    np.testing.assert_array_equal(t0, [2, -1, -1])
    assert excluded == 1
    r = metrics_from_steps(t, k=1, windows=(), cases="injected", n_resamples=0, warn=False)
    a = r["action"]
    assert a.n_cases == 1 and a.case_rate[1].value == 1.0
    assert a.settings["cases"] == "injected"
    assert any("not cases" in n for n in a.notes)
    with pytest.raises(ValueError, match="needs an 'injected' column"):
        injected_case_times(
            steps_to_episodes({k: v for k, v in table.items() if k != "injected"}), "action"
        )


def test_metrics_from_episodes_duck_typed():
    ea, es, L, _, hor, sub = episodes(2)

    class Eps:  # stands in for recapa_jax.episodes.Episodes (no jax needed)
        error_action = ea
        error_subgoal = es
        lengths = L
        subgoal_index = sub
        horizon = hor
        family = np.tile(np.array([[0, 1, 2]]), (30, 1))

    r = metrics_from_episodes(Eps(), k=2, n_resamples=0, warn=False)
    assert r["action"].settings["match_on"] == ["subgoal", "horizon", "category"]
    # the category of an episode is the family of its first clause, family[:, 0]
    ref = error_propagation(
        ea,
        L,
        k=2,
        subgoal=sub,
        horizon=hor,
        category=Eps.family[:, 0],
        n_resamples=0,
        warn=False,
    )
    assert r["action"].to_dict()["epr"] == ref.to_dict()["epr"]
