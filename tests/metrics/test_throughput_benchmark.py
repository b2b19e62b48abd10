"""``python -m benchmarks.metrics_throughput`` reports time and peak memory (tiny sizes)."""

import json

from benchmarks import metrics_throughput


def test_benchmark_reports_time_and_peak_memory(tmp_path, capsys):
    log = tmp_path / "steps.csv"
    log.write_text(
        "episode,step,error_action,error_subgoal\n"
        + "".join(f"{i},{t},{int((i + t) % 4 == 0)},0\n" for i in range(60) for t in range(8))
    )
    out = tmp_path / "bench.json"
    argv = ["--episodes", "400", "--length", "20", "--resamples", "20", "--lags", "3"]
    assert metrics_throughput.main([*argv, "--log", str(log), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "peak MB" in text and "CLI on a log" in text and "steps.csv" in text
    d = json.loads(out.read_text())
    for row in d["results"]:
        assert row["total_s"] > 0 and row["call_peak_mb"] >= 0 and row["process_peak_mb"] > 0
    (run,) = d["logs"]
    assert run["returncode"] == 0 and run["rows"] == 480 and run["n_episodes"] == 60
    assert run["wall_s"] > 0 and run["peak_rss_mb"] > 0
