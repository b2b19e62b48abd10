"""Data parallelism: 1 device vs 4 forced CPU devices, and two CPU processes on localhost
under jax.distributed, give the same losses (subprocesses: XLA_FLAGS and jax.distributed
must be set before JAX starts)."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from subprocess_env import forced_cpu_env

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
WORKER = os.path.join(HERE, "sharding_worker.py")


def _env(devices: int) -> dict:
    return forced_cpu_env(devices)


def _result(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, stdout[-3000:]
    return json.loads(lines[-1][len("RESULT ") :])


def _same(a: list, b: list):
    assert len(a) == len(b) == 3
    for step, (x, y) in enumerate(zip(a, b, strict=True)):
        assert set(x) == set(y)
        for k in x:
            np.testing.assert_allclose(
                x[k], y[k], rtol=2e-4, atol=2e-5, err_msg=f"step {step} metric {k}"
            )


@pytest.fixture(scope="module")
def devices_run():
    proc = subprocess.run(
        [sys.executable, WORKER, "devices"],
        env=_env(4),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    return _result(proc.stdout)


@pytest.mark.slow
def test_four_devices_match_one(devices_run):
    assert devices_run["num_devices"] == 4
    _same(devices_run["one"], devices_run["all"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_match_one(devices_run):
    addr = f"127.0.0.1:{_free_port()}"
    procs = [
        subprocess.Popen(
            [sys.executable, WORKER, "multiprocess", addr, "2", str(i)],
            env=_env(1),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=900))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-5000:]
    res = _result(outs[0][0])
    assert res["processes"] == 2 and res["num_devices"] == 2
    _same(devices_run["one"], res["multi"])
    np.testing.assert_allclose(res["host_batch"], res["host_batch_expected"], rtol=1e-5)
