"""The command line: bounded lags, windows, closed pipes, atomic outputs, help."""

import ast
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from recapa_jax import metrics
from recapa_jax.files import atomic_path, write_text
from recapa_jax.metrics.io.cli import build_parser, main


def write_csv(path, E=30, T=12, seed=0):
    rng = np.random.default_rng(seed)
    with open(path, "w") as fh:
        fh.write("episode,step,error_action,error_subgoal\n")
        for i in range(E):
            for t in range(T - i % 3):
                fh.write(f"{i},{t},{int(rng.random() < 0.3)},{int(rng.random() < 0.1)}\n")
    return str(path)


def test_huge_k_is_capped_at_the_longest_episode(tmp_path, capsys):
    log = write_csv(tmp_path / "log.csv")
    out = tmp_path / "out.json"
    assert main([log, "--k", "100000", "--windows", "3,50", "--json", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: --k 1..100000 exceeds the longest episode (12 steps): lags capped at 11" in err
    assert "--windows [50] exceed the longest episode" in err
    d = json.loads(out.read_text())
    assert list(d["action"]["epr"]) == [str(k) for k in range(1, 12)]
    assert list(d["action"]["auc_epr"]) == ["3"]
    assert main([log, "--k", "200..300"]) == 2
    assert "no lag is shorter than the longest episode (12 steps)" in capsys.readouterr().err


def test_windows_is_a_list_of_window_sizes(tmp_path, capsys):
    log = write_csv(tmp_path / "log.csv")
    for arg, keys in (("5", ["5"]), ("3,5", ["3", "5"]), ("2,4,6", ["2", "4", "6"])):
        out = tmp_path / f"w{arg}.json"
        assert main([log, "--windows", arg, "--resamples", "0", "--json", str(out), "--quiet"]) == 0
        d = json.loads(out.read_text())
        assert list(d["action"]["auc_epr"]) == keys and list(d["action"]["auc_pac"]) == keys
    help_text = " ".join(build_parser().format_help().split())
    assert "and 5 reports W=5 only" in help_text
    assert "--pac-min-cases" in help_text and "PAC rule" in help_text


def test_closed_stdout_keeps_the_json_and_exits_quietly(tmp_path):
    # more table lines than a pipe holds (64 KB): 50 episodes of 800 steps, lags 1..700
    path = tmp_path / "long.csv"
    rng = np.random.default_rng(1)
    with open(path, "w") as fh:
        fh.write("episode,step,error_action,error_subgoal\n")
        for i in range(50):
            e = rng.random(800) < 0.05
            fh.writelines(f"{i},{t},{int(v)},0\n" for t, v in enumerate(e))
    out = tmp_path / "out.json"
    cmd = [sys.executable, "-m", "recapa_jax.metrics", str(path), "--k", "700"]
    cmd += ["--resamples", "0", "--json", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = p.stdout.readline()
    p.stdout.close()  # like `| head -1`
    rc = p.wait(timeout=120)
    err = p.stderr.read().decode()
    p.stderr.close()
    assert first.startswith(b"== long ==")
    assert rc == 141, (rc, err)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert json.loads(out.read_text())["action"]["n_episodes"] == 50


def test_outputs_are_replaced_atomically(tmp_path):
    target = tmp_path / "sub" / "r.json"
    write_text(target, "old\n")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        with open(tmp, "w") as fh:
            fh.write("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "old\n"  # the previous file survives
    assert os.listdir(tmp_path / "sub") == ["r.json"]  # no temporary file left
    write_text(target, "new\n")
    assert target.read_text() == "new\n" and os.listdir(tmp_path / "sub") == ["r.json"]


def test_cli_writes_files_and_leaves_no_temporaries(tmp_path, capsys):
    log = write_csv(tmp_path / "log.csv")
    out = tmp_path / "o" / "m.json"
    assert main([log, "--k", "3", "--resamples", "20", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.rstrip().endswith(f"wrote {out}") and "level 'action'" in printed
    assert os.listdir(tmp_path / "o") == ["m.json"]
    assert json.loads(out.read_text())["action"]["settings"]["pac_min_cases"] == 20


def test_metrics_imports_sit_at_the_module_top():
    # matplotlib (plots only) is the one lazy import: --help and the tables need none of it
    lazy = {}
    for path in pathlib.Path(metrics.__file__).parent.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for f in ast.walk(tree):
            if isinstance(f, ast.FunctionDef):
                names = [
                    n.module if isinstance(n, ast.ImportFrom) else n.names[0].name
                    for n in ast.walk(f)
                    if isinstance(n, ast.Import | ast.ImportFrom)
                ]
                if names:
                    lazy[f"{path.name}:{f.name}"] = names
    assert lazy == {
        "curves.py:plot_curves": ["matplotlib.backends.backend_agg", "matplotlib.figure"]
    }
