"""One writer per results folder (recapa_jax.run_lock): a second run into a folder in use
is refused in one line naming the holder, before it writes anything; a lock left by a
process that died is taken over, said in one line; a clean exit leaves the lock free."""

import os
import signal
import socket
import subprocess
import sys

import pytest
from subprocess_env import ROOT

from experiments import ablations, train_babyai, train_mjx
from recapa_jax import run_lock
from recapa_jax.errors import RunFolderError

HOLD = (
    "import sys, time; from recapa_jax import run_lock\n"
    "with run_lock.hold(sys.argv[1]):\n    print('held', flush=True); time.sleep(600)\n"
)


def _holder(out):
    """A child process holding ``out``'s lock (it sleeps until killed)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, out], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_folder_in_use_is_refused_and_a_dead_holders_lock_taken_over(tmp_path, capsys):
    out = str(tmp_path / "F")
    proc = _holder(out)
    try:
        holder = f"process {proc.pid} on {socket.gethostname()}"
        with pytest.raises(RunFolderError, match=f"in use by {holder}"), run_lock.hold(out):
            pass
        # every entry point that writes a results folder refuses it, exit 1, one line
        for main, argv in (
            (train_mjx.main, ["--preset", "tiny"]),
            (train_babyai.main, ["--preset", "babyai_tiny"]),
            (ablations.main, ["--preset", "tiny", "--variants", "hpcc_full", "--seeds", "1"]),
        ):
            assert main([*argv, "--out", out, "--quiet"]) == 1, main
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith(f"error: {out} is in use by {holder}")
        assert os.listdir(out) == [run_lock.LOCK_NAME]  # nothing written
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    lines = []
    with run_lock.hold(out, echo=lines.append):
        assert lines == [f"taking over the lock of {out} left by {holder}, which has ended"]
        mine = open(os.path.join(out, run_lock.LOCK_NAME)).read().split()
        assert mine == [str(os.getpid()), socket.gethostname()]
    # a clean exit frees the lock and empties the file: the next run says nothing
    assert open(os.path.join(out, run_lock.LOCK_NAME)).read() == ""
    with run_lock.hold(out, echo=lines.append):
        pass
    assert len(lines) == 1
