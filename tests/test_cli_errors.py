"""run_cli: every known fault is ONE ``error:`` line on stderr with a consistent exit code;
``--debug`` / RECAPA_DEBUG=1 show the traceback; bugs keep theirs; a broken stdout pipe
exits quietly."""

import errno
import os
import subprocess
import sys
import textwrap

import pytest

from recapa_jax import errors as E
from recapa_jax.config import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _raiser(exc):
    def main(argv):
        raise exc

    return main


def _run(capsys, main, argv=()):
    code = E.run_cli(main, list(argv))
    out = capsys.readouterr()
    return code, out.err.splitlines(), out.out


def _enospc(path):
    err = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
    err.operation = "writing"
    return err


@pytest.mark.parametrize(
    "exc, code, line",
    [
        (E.UsageError("--episodes must be positive, got -3"), 2, "--episodes must be positive"),
        (ConfigError("unknown field train.lr"), 2, "unknown field train.lr"),
        (E.RunFolderError("cannot use x as the results folder: it is a file"), 1, "it is a file"),
        (E.ManifestMismatchError("x holds results of another configuration"), 1, "another"),
        (FloatingPointError("non-finite loss at step 3"), 1, "non-finite loss at step 3"),
        (_enospc("results/x/metrics.json"), 1, "no space left on device while writing results/x/"),
        (PermissionError(errno.EACCES, "Permission denied", "/r/o"), 1, "permission denied: /r/o"),
        (OSError(errno.EROFS, "Read-only file system", "/r"), 1, "read-only file system: /r"),
        (KeyboardInterrupt(), 130, "interrupted"),
    ],
)
def test_known_faults_are_one_line(capsys, exc, code, line):
    got, err, _ = _run(capsys, _raiser(exc))
    assert got == code
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert line in err[0]


def _ours(source):
    """``main`` defined in a module of this project (where validation ValueErrors come from)."""
    namespace = {"__name__": "recapa_jax.some_validation"}
    exec(compile(source, "recapa_jax/some_validation.py", "exec"), namespace)
    return namespace["main"]


def test_value_errors_of_our_code_are_usage_errors_library_ones_bugs(capsys):
    main = _ours("def main(argv):\n    raise ValueError('bad value\\n  expected one of a, b')")
    code, err, _ = _run(capsys, main)
    assert code == 2 and err == ["error: bad value expected one of a, b"]

    def library_bug(argv):
        import numpy as np

        np.reshape(np.arange(3), (2, 2))

    code, err, _ = _run(capsys, library_bug)
    assert code == 1 and err[0].startswith("Traceback") and err[-1].startswith("ValueError")


def test_checkpoint_errors_are_runtime_faults(capsys):
    from recapa_jax.train.checkpoint import CheckpointCorruptError, CheckpointMismatchError

    for exc in (CheckpointCorruptError("step 500 is corrupt"), CheckpointMismatchError("x")):
        code, err, _ = _run(capsys, _raiser(exc))
        assert code == 1 and len(err) == 1 and err[0].startswith("error: ")


def test_missing_file_names_the_path(capsys, tmp_path):
    def main(argv):
        open(tmp_path / "nope" / "x.json").read()

    code, err, _ = _run(capsys, main)
    assert code == 1
    assert err == [f"error: no such file or directory: {tmp_path / 'nope' / 'x.json'}"]


def test_disk_full_found_in_a_wrapped_error(capsys):
    def wrapped(argv):  # what orbax / TensorStore do: their own exception, cause chained
        try:
            raise _enospc("out/checkpoints/500")
        except OSError as err:
            raise RuntimeError("async save failed\n  spec: {...200 lines...}") from err

    code, err, _ = _run(capsys, wrapped)
    assert code == 1 and len(err) == 1
    assert "no space left on device" in err[0] and "out/checkpoints/500" in err[0]
    # only in the message (an errno formatted into a ValueError): still a disk fault, exit 1
    msg = ValueError("Error writing local file: [Errno 28] No space left on device: '/o/x'")
    code, err, _ = _run(capsys, _raiser(msg))
    assert code == 1 and err == ["error: no space left on device: /o/x"]


def test_a_bug_keeps_its_traceback(capsys):
    code, err, _ = _run(capsys, _raiser(TypeError("unsupported operand")))
    assert code == 1
    assert err[0].startswith("Traceback") and err[-1] == "TypeError: unsupported operand"


def test_debug_shows_the_traceback_with_the_same_code(capsys, monkeypatch):
    seen = []

    def main(argv):
        seen.append(list(argv))
        raise E.UsageError("bad --demos")

    code, err, _ = _run(capsys, main, ["--demos", "3", "--debug"])
    assert code == 2 and seen == [["--demos", "3"]]  # --debug removed before main
    assert err[0].startswith("Traceback") and err[-1] == "error: bad --demos"
    monkeypatch.setenv("RECAPA_DEBUG", "1")
    code, err, _ = _run(capsys, main)
    assert code == 2 and err[0].startswith("Traceback")


def test_exit_codes_of_normal_ends(capsys):
    assert E.run_cli(lambda argv: None, []) == 0
    assert E.run_cli(lambda argv: 3, []) == 3

    def argparse_error(argv):
        raise SystemExit(2)

    assert E.run_cli(argparse_error, []) == 2
    capsys.readouterr()


def test_run_warning_is_one_line(capsys):
    def main(argv):
        E.warn("checkpoint step 500 corrupt (x);\n resuming from step 450")
        print("done")

    code, err, out = _run(capsys, main)
    assert code == 0 and out == "done\n"
    assert err == ["warning: checkpoint step 500 corrupt (x); resuming from step 450"]


def test_format_diffs_lists_at_most_six_fields():
    diffs = [(f"s.f{i}", i, i + 1) for i in range(9)]
    text = E.format_diffs(diffs)
    assert text.startswith("s.f0 (0 -> 1), s.f1 (1 -> 2), s.f2 (2 -> 3), s.f3, s.f4, s.f5")
    assert text.endswith("and 3 more")
    assert E.diff_fields({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3, "d": 4}}) == [
        ("a.c", 2, 3),
        ("a.d", "<missing>", 4),
    ]


def test_broken_stdout_pipe_exits_quietly_after_writing_results(tmp_path):
    script = textwrap.dedent(
        f"""
        import sys
        from recapa_jax.errors import run_cli
        from recapa_jax.files import write_json

        def main(argv):
            write_json({str(tmp_path / "metrics.json")!r}, {{"ok": 1}})
            for i in range(200000):
                print("row", i)

        sys.exit(run_cli(main))
        """
    )
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=ROOT,
    )
    assert proc.stdout.readline() == b"row 0\n"
    proc.stdout.close()  # `| head -1`
    stderr = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == E.EXIT_BROKEN_PIPE
    assert stderr == ""
    assert (tmp_path / "metrics.json").read_text() == '{\n  "ok": 1\n}\n'


def test_entry_point_help_prints_no_warp_import_noise():
    """mujoco-mjx prints ``Failed to import warp`` when warp-lang is absent; not here."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.train_mjx", "--help"],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0 and "--preset" in proc.stdout, proc.stderr
    assert "Failed to import" not in proc.stderr and "Failed to import" not in proc.stdout


class _FullDisk:
    """A file whose writes stop with ENOSPC after ``room`` bytes (what a full disk does)."""

    def __init__(self, f, room):
        self.f, self.room = f, room

    def write(self, data):
        if len(data) > self.room:
            self.f.write(data[: self.room])
            self.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self.f.write(data)

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


@pytest.mark.parametrize("kind", ["json", "jsonl", "npz"])
def test_disk_full_mid_write_keeps_the_old_file(tmp_path, monkeypatch, capsys, kind):
    import numpy as np

    from recapa_jax import files

    path = str(tmp_path / f"out.{kind}")
    write = {
        "json": lambda: files.write_json(path, {"rows": list(range(2000))}),
        "jsonl": lambda: files.write_jsonl(path, {"a": np.arange(2000), "b": np.ones(2000)}),
        "npz": lambda: files.write_npz(path, {"x": np.random.default_rng(0).normal(size=5000)}),
    }[kind]
    write()
    before = open(path, "rb").read()
    real_open = open
    monkeypatch.setattr(
        files, "open", lambda p, m="r": _FullDisk(real_open(p, m), 100), raising=False
    )
    with pytest.raises(OSError) as info:
        write()
    assert info.value.errno == errno.ENOSPC and info.value.filename == path
    assert open(path, "rb").read() == before  # the old file is intact
    assert sorted(os.listdir(tmp_path)) == [f"out.{kind}"]  # and the temp file is gone
    code = E.run_cli(lambda argv: write(), [])
    assert code == 1
    assert capsys.readouterr().err == f"error: no space left on device while writing {path}\n"


def test_unwritable_temp_file_names_the_target(tmp_path, monkeypatch):
    from recapa_jax import files

    path = str(tmp_path / "metrics.json")

    def refuse(prefix, suffix, dir):
        raise PermissionError(errno.EACCES, "Permission denied", os.path.join(dir, prefix + "x"))

    monkeypatch.setattr(files.tempfile, "mkstemp", refuse)
    with pytest.raises(PermissionError) as info:
        files.write_json(path, {"a": 1})
    assert E.describe_os_error(info.value) == f"permission denied while writing {path}"
