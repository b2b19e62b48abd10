"""Preemption: a SIGTERM during training (in a subprocess: the exit code) finishes the
step, saves a checkpoint, says in one line where it stopped and how to resume, and exits
143; the resumed run equals the uninterrupted one. SIGINT is caught the same way."""

import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest
from preempt_worker import run
from subprocess_env import ROOT

from recapa_jax.train import loop

WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "preempt_worker.py")


@pytest.mark.slow
def test_a_signal_stops_after_the_step_with_a_checkpoint_and_the_rerun_resumes(tmp_path):
    workdir = str(tmp_path / "run")
    ckpts = os.path.join(workdir, "checkpoints")
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(
        [sys.executable, WORKER, workdir, "2"], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr[-3000:]
    line = f"stopped by SIGTERM after step 3 of 8: checkpoint in {ckpts}; rerun the same "
    assert proc.stderr.strip().splitlines()[-1] == line + "command to resume"
    assert sorted(os.listdir(ckpts)) == ["3"]
    resumed = run(workdir)
    reference = run()
    assert [s for s, _ in resumed.history] == list(range(3, 8))
    assert resumed.history == reference.history[3:]
    jax.tree.map(np.testing.assert_array_equal, resumed.params, reference.params)


def test_sigint_and_sigterm_are_caught_once_then_the_handlers_are_restored():
    before = {s: signal.getsignal(s) for s in loop.STOP_SIGNALS}
    with loop._catch_stop_signals() as caught:
        os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt: recorded
        assert caught == [signal.SIGINT]
        assert signal.getsignal(signal.SIGINT) is before[signal.SIGINT]  # a second acts
    assert {s: signal.getsignal(s) for s in loop.STOP_SIGNALS} == before
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
    assert issubclass(loop.Preempted, SystemExit)  # run_cli returns its code: 128 + signal
