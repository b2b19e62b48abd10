"""Result objects, JSON layout, comparisons, grouping, robustness, plots and the CLI."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from recapa_jax.metrics import (
    FORMAT,
    MetricsOptions,
    compare,
    error_propagation,
    group_metrics,
    matching_robustness,
    metrics_from_arrays,
    plot_curves,
    simulate_markov_errors,
    steps_to_episodes,
)
from recapa_jax.metrics.io.cli import main


def markov_table(E, a, b, seed, T=30):
    ea, L = simulate_markov_errors(E, T, a, b, seed=seed)
    es, _ = simulate_markov_errors(E, T, a / 2, b / 2, seed=seed + 1)
    rng = np.random.default_rng(seed)
    L = rng.integers(15, T + 1, E)
    fam = np.array(["pick", "heat"])[np.arange(E) % 2]
    rows = {
        "episode": [],
        "step": [],
        "error_action": [],
        "error_subgoal": [],
        "family": [],
        "subgoal_id": [],
    }
    for i in range(E):
        for t in range(L[i]):
            rows["episode"].append(i)
            rows["step"].append(t)
            rows["error_action"].append(int(ea[i, t]))
            rows["error_subgoal"].append(int(es[i, t]))
            rows["family"].append(fam[i])
            rows["subgoal_id"].append(t // 10)
    return rows


def write_jsonl(path, rows):
    keys = list(rows)
    with open(path, "w") as fh:
        for j in range(len(rows["episode"])):
            fh.write(json.dumps({k: rows[k][j] for k in keys}) + "\n")


def test_json_layout_is_stable():
    e, L = simulate_markov_errors(300, 20, 0.6, 0.1, seed=0)
    res = metrics_from_arrays(
        {"action": e, "subgoal": e}, L, options=MetricsOptions(k=4, n_resamples=30, warn=False)
    )
    d = json.loads(res.to_json())
    assert list(d) == ["action", "subgoal"]
    lvl = d["action"]
    assert lvl["format"] == FORMAT and lvl["level"] == "action"
    assert list(lvl["epr"]) == ["1", "2", "3", "4"]
    est = lvl["epr"]["2"]
    assert set(est) == {"value", "ci", "n"} and len(est["ci"]) == 2
    assert isinstance(est["n"], int)
    assert list(lvl["pac_ratio"]) == ["1", "2", "3", "4"]
    assert list(lvl["auc_epr"]) == ["3", "5"] and list(lvl["auc_pac"]) == ["3", "5"]
    for key in ("pac_slope", "epr_slope"):
        assert set(lvl[key]) >= {"value", "ci", "n"}
    s = lvl["settings"]
    for key in (
        "estimator",
        "ipcw",
        "ipcw_strata",
        "match_on",
        "lags",
        "windows",
        "pac_range",
        "pac_eps",
        "n_resamples",
        "seed",
        "confidence",
    ):
        assert key in s
    assert set(lvl["censoring"]) == {
        "quantile",
        "remaining_horizon_quantile",
        "max_safe_lag",
        "flagged",
    }
    assert "ipcw_coverage" in lvl["diagnostics"]


def test_nan_becomes_null_with_reason(tmp_path):
    e = np.zeros((4, 5), dtype=bool)
    res = metrics_from_arrays({"action": e}, options=MetricsOptions(k=2, n_resamples=5, warn=False))
    text = res.to_json(tmp_path / "r.json")
    assert "NaN" not in text
    d = json.loads((tmp_path / "r.json").read_text())
    assert d["action"]["epr"]["1"] == {
        "value": None,
        "ci": [None, None],
        "n": 0,
        "reason": "no episode has an error at level 'action' (no cases)",
    }


def test_tables_print():
    e, L = simulate_markov_errors(200, 20, 0.6, 0.1, seed=0)
    r = error_propagation(e, L, k=12, n_resamples=20, warn=False)
    text = str(r)
    assert "EPR_k" in text and "AUC-EPR_3" in text and "PAC (-slope ln q" in text
    assert "*censoring" in text  # lags beyond the guard are marked


def test_compare_difference_and_relative_reduction():
    ea, La = simulate_markov_errors(3000, 30, 0.7, 0.1, seed=1)  # EPR_1 = 0.6
    eb, Lb = simulate_markov_errors(3000, 30, 0.4, 0.1, seed=2)  # EPR_1 = 0.3
    opts = MetricsOptions(k=3, n_resamples=200, warn=False)
    ra = metrics_from_arrays({"action": ea}, La, options=opts, label="base")
    rb = metrics_from_arrays({"action": eb}, Lb, options=opts.replace(seed=1), label="ours")
    c = compare(ra, rb)
    row = c.rows["action"]["EPR_1"]
    assert row["difference"].value == pytest.approx(
        rb["action"].epr[1].value - ra["action"].epr[1].value
    )
    lo, hi = row["difference"].ci
    assert lo <= -0.3 <= hi
    rel = row["relative_reduction"]
    assert rel.ci[0] <= 0.5 <= rel.ci[1]  # (0.6 - 0.3) / 0.6
    d = c.to_dict()
    assert d["difference"] == "other - reference"
    assert "EPR_1" in d["levels"]["action"] and "AUC-PAC_5" in d["levels"]["action"]
    assert "rel. reduction" in str(c)
    with pytest.raises(ValueError, match="not independent"):
        compare(ra, metrics_from_arrays({"action": eb}, Lb, options=opts))


def test_group_by_family_and_length():
    rows = markov_table(200, 0.6, 0.1, seed=3)
    table = steps_to_episodes(rows)
    g = group_metrics(table, by="category", k=3, n_resamples=20, warn=False)
    assert list(g.groups) == ["heat", "pick"]
    assert sum(r["action"].n_episodes for r in g.groups.values()) == 200
    gl = group_metrics(table, by="length", bins=[20, 25], k=3, n_resamples=20, warn=False)
    assert list(gl.groups) == ["<20", "[20,25)", ">=25"]
    text = str(gl)
    assert "PAC slope" in text and "[20,25)" in text
    assert json.dumps(gl.to_dict(), allow_nan=False)
    with pytest.raises(ValueError, match="cannot group by 'horizon'"):
        group_metrics(table, by="horizon")
    with pytest.raises(ValueError, match="changes within episodes"):
        t2 = steps_to_episodes({**rows, "family": rows["subgoal_id"]})
        group_metrics(t2, by="category")


def test_matching_robustness_report():
    e, L = simulate_markov_errors(1500, 30, 0.6, 0.1, seed=4)
    rng = np.random.default_rng(0)
    sub = rng.integers(0, 3, e.shape)
    cat = rng.integers(0, 2, 1500)
    lat = rng.normal(size=e.shape + (2,))
    rep = matching_robustness(
        e,
        L,
        subgoal=sub,
        category=cat,
        latent=lat,
        k=3,
        n_resamples=50,
        warn=False,
        max_latent_pairs=10**8,
    )
    assert rep.reference == "subgoal+category"
    assert "none (all controls)" in rep.results
    assert "subgoal+category [other episodes]" in rep.results
    assert "subgoal+category+latent [cosine]" in rep.results
    # the chain ignores context: every choice agrees within the reference CI at k=1
    assert rep.stable["EPR_1"]
    assert rep.spread["EPR_1"] < 0.05
    assert "spread" in str(rep)
    assert json.dumps(rep.to_dict(), allow_nan=False)


def test_plot_curves(tmp_path):
    e, L = simulate_markov_errors(300, 20, 0.6, 0.1, seed=0)
    opts = MetricsOptions(k=5, n_resamples=20, warn=False)
    a = metrics_from_arrays({"action": e, "subgoal": e}, L, options=opts, label="a")
    b = metrics_from_arrays({"action": e, "subgoal": e}, L, options=opts.replace(seed=1), label="b")
    out = plot_curves([a, b], tmp_path / "sub" / "curves.png", title="t")
    assert (tmp_path / "sub" / "curves.png").stat().st_size > 1000
    assert out.endswith("curves.png")
    plot_curves(a["action"], tmp_path / "one.png")
    with pytest.raises(ValueError, match="labels"):
        plot_curves([a, b], tmp_path / "x.png", labels=["only one"])


def test_cli_end_to_end(tmp_path, capsys):
    write_jsonl(tmp_path / "ours.jsonl", markov_table(150, 0.4, 0.1, seed=5))
    write_jsonl(tmp_path / "base.jsonl", markov_table(150, 0.7, 0.1, seed=6))
    rc = main(
        [
            str(tmp_path / "ours.jsonl"),
            "--k",
            "1..4",
            "--resamples",
            "50",
            "--json",
            str(tmp_path / "out.json"),
            "--plot",
            str(tmp_path / "p.png"),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "level 'action'" in out and "level 'subgoal'" in out
    d = json.loads((tmp_path / "out.json").read_text())
    assert list(d) == ["action", "subgoal"]
    assert list(d["action"]["epr"]) == ["1", "2", "3", "4"]
    assert d["action"]["settings"]["estimator"] == "matched"  # family + subgoal_id present
    assert (tmp_path / "p.png").exists()
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]  # atomic writes, no leftovers

    rc = main(
        [
            str(tmp_path / "base.jsonl"),
            "--compare",
            str(tmp_path / "ours.jsonl"),
            "--level",
            "action",
            "--k",
            "3",
            "--resamples",
            "50",
            "--estimator",
            "simple",
            "--no-context",
            "--json",
            str(tmp_path / "cmp.json"),
            "--plot",
            str(tmp_path / "cmp.png"),
            "--quiet",
        ]
    )
    assert rc == 0
    d = json.loads((tmp_path / "cmp.json").read_text())
    assert list(d["models"]) == ["base", "ours"]
    assert d["comparisons"][0]["other"] == "ours"
    assert list(d["models"]["base"]) == ["action"]

    rc = main(
        [
            str(tmp_path / "ours.jsonl"),
            "--k",
            "2",
            "--resamples",
            "20",
            "--robustness",
            "--match-on",
            "family,subgoal",
            "--json",
            str(tmp_path / "rb.json"),
            "--quiet",
        ]
    )
    assert rc == 0
    d = json.loads((tmp_path / "rb.json").read_text())
    assert d["action"]["settings"]["match_on"] == ["category", "subgoal"]
    assert d["subgoal"]["robustness"]["reference"] == "subgoal+category"

    rc = main(
        [
            str(tmp_path / "ours.jsonl"),
            "--group-by",
            "family",
            "--k",
            "3",
            "--resamples",
            "20",
            "--json",
            str(tmp_path / "g.json"),
            "--quiet",
        ]
    )
    assert rc == 0
    assert set(json.loads((tmp_path / "g.json").read_text())["groups"]) == {"heat", "pick"}


def test_cli_errors(tmp_path, capsys):
    write_jsonl(tmp_path / "log.jsonl", markov_table(20, 0.4, 0.1, seed=5))
    log = str(tmp_path / "log.jsonl")
    # usage errors: exit 2, one line "error: ..."
    for argv, needle in [
        ([log, "--level", "trajectory"], "invalid choice"),
        ([log, "--k", "three"], "cannot read lags"),
        ([log, "--column", "colour=x"], "unknown logical column"),
        ([log, "--match-on", "colour"], "unknown matching key"),
        ([log, "--resamples", "10000000"], "<= 100000"),
        ([log, "--windows", "0"], "window sizes"),
        ([log, "--bins", "1,2"], "--bins needs --group-by"),
        ([log, "--estimator", "simple", "--match-on", "subgoal"], "estimator='matched' only"),
        ([log, "--no-context", "--match-on", "subgoal"], "no 'subgoal' context"),
        ([], "required: LOG"),
        ([log, "--group-by", "horizon"], "cannot group by 'horizon'"),
        ([log, "--cases", "injected"], "needs an 'injected' column"),
    ]:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and needle in err, (argv, err)
        assert err.count("\n") == 1 and "Traceback" not in err, err
    # runtime faults: exit 1
    assert main([str(tmp_path / "missing.jsonl")]) == 1
    err = capsys.readouterr().err
    assert err == f"error: no such file or directory: {tmp_path / 'missing.jsonl'}\n"
    assert main([str(tmp_path)]) == 1  # a folder: no format from the extension
    assert capsys.readouterr().err.startswith("error: ")
    (tmp_path / "bad.jsonl").write_text('{"episode": 0, "step": 0}\n{oops\n')
    assert main([str(tmp_path / "bad.jsonl")]) == 1
    assert "line 2 is not valid JSON" in capsys.readouterr().err
    (tmp_path / "flag.csv").write_text("episode,step,error_action,error_subgoal\n0,0,2,0\n")
    assert main([str(tmp_path / "flag.csv")]) == 1
    assert "'error_action' at line 2 has value 2" in capsys.readouterr().err
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro").chmod(0o500)
    try:
        rc = main([log, "--json", str(tmp_path / "ro" / "out.json"), "--quiet"])
        err = capsys.readouterr().err
        if os.access(tmp_path / "ro", os.W_OK):  # running as a user that ignores modes
            assert rc == 0
        else:
            assert rc == 1 and "permission denied" in err, err
    finally:
        (tmp_path / "ro").chmod(0o700)
    assert main([log, "--json", str(tmp_path), "--quiet"]) == 1  # a folder as output
    assert "is a directory" in capsys.readouterr().err


def test_cli_debug_shows_the_traceback(tmp_path, monkeypatch, capsys):
    assert main([str(tmp_path / "missing.jsonl"), "--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.jsonl")]) == 1
    assert "Traceback" not in capsys.readouterr().err
    monkeypatch.setenv("RECAPA_DEBUG", "1")
    assert main([str(tmp_path / "missing.jsonl")]) == 1
    assert "FileNotFoundError" in capsys.readouterr().err


def test_cli_help_as_module():
    p = subprocess.run(
        [sys.executable, "-m", "recapa_jax.metrics", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--compare" in p.stdout and "--json" in p.stdout and "EPR" in p.stdout


def test_lag_strings():
    from recapa_jax.metrics import parse_lags

    assert parse_lags("1..4") == (1, 2, 3, 4)
    assert parse_lags("2-3") == (2, 3)
    assert parse_lags("1,5,3") == (1, 3, 5)
    assert parse_lags("3") == (1, 2, 3)
