"""``python -m benchmarks.scaling --quick`` on 2 forced CPU devices: rows for 1 and 2
devices, weak and strong, train and rollout, with positive throughputs and efficiencies
(a subprocess: XLA_FLAGS must be set before JAX starts)."""

import json
import os
import subprocess
import sys

import pytest
from subprocess_env import forced_cpu_env

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _env(devices: int) -> dict:
    return forced_cpu_env(devices)


def test_help():
    r = subprocess.run(
        [sys.executable, "-m", "benchmarks.scaling", "--help"],
        cwd=ROOT,
        env=_env(1),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and "--per-device-batch" in r.stdout, r.stderr[-2000:]


@pytest.mark.slow
def test_quick_run_on_two_devices(tmp_path):
    out, plot = tmp_path / "scaling.json", tmp_path / "scaling.png"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.scaling",
            "--quick",
            # the cheapest programs (compile time dominates): stage 1 of the train step
            # alone (the sharded rollout: tests/envs/test_rollout_sharding.py)
            "--benches",
            "train",
            "--stage",
            "1",
            "--json",
            str(out),
            "--plot",
            str(plot),
        ],
        cwd=ROOT,
        env=_env(2),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-5000:]
    res = json.loads(out.read_text())
    assert res["device"]["device_count"] == 2
    rows = res["rows"]
    got = {(x["bench"], x["scaling"], x["devices"]) for x in rows}
    want = {("train", s, k) for s in ("weak", "strong") for k in (1, 2)}
    assert got == want
    for x in rows:
        assert x["throughput"] > 0 and x["efficiency"] > 0, x
        if x["devices"] == 1:
            assert x["efficiency"] == pytest.approx(1.0)
        assert x["steps_per_s"] > 0 and x["samples_per_s"] == x["throughput"]
    size = {(x["scaling"], x["devices"]): x["global_size"] for x in rows}
    assert size["weak", 2] == 2 * size["weak", 1]
    assert size["strong", 1] == size["strong", 2]
    assert plot.stat().st_size > 0
    assert "speedup" in r.stdout, r.stdout[-2000:]  # the table was printed
