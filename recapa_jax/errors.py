"""Error lines, not tracebacks: the exceptions a run reports to its user, and the wrapper
every entry point runs its ``main`` under.

:func:`run_cli` turns what a user can act on into ONE line on stderr and an exit code:

- 2, ``error: <message>``: :class:`UsageError`, ``ConfigError`` and any other
  ``ValueError`` raised in this project's code (bad arguments, values or inputs);
- 1, ``error: <message>``: :class:`RunError` (folder, manifest and checkpoint faults) and
  ``FloatingPointError`` (a non-finite loss);
- 1, ``error: <errno meaning>[ while <doing>] <path>``: ``OSError``, also one found in the
  cause chain or the message of another exception (orbax and TensorStore wrap them);
- 130, ``error: interrupted``; 141, nothing printed: ``BrokenPipeError`` on stdout
  (``... | head``); ``SystemExit`` (argparse): its code;
- anything else is a bug and keeps its traceback, exit 1 (a ``ValueError`` raised inside
  JAX, orbax or NumPy included).

``--debug`` in ``argv`` or ``RECAPA_DEBUG=1`` prints the traceback too, same exit code.
:class:`RunWarning` (a fault the run works around) prints as one ``warning:`` line.
This module imports nothing heavy (no JAX): every entry point imports it first."""

from __future__ import annotations

import contextlib
import errno as errno_lib
import os
import re
import select
import sys
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a program killed by it

DEBUG_FLAG = "--debug"
DEBUG_ENV = "RECAPA_DEBUG"
DEBUG_HELP = "--debug (or RECAPA_DEBUG=1) shows the traceback of an error"

# The two ways on from a folder that holds other results (used in every refusal message).
WAYS_ON = "rerun with --out <another folder> to keep them, or with --overwrite to replace them"

MAX_LINE = 600  # characters of one error line (the rest is cut, with "...")


class UsageError(ValueError):
    """A bad argument or value given by the user (exit code 2). Scripts raise it from
    their own validation: ``raise UsageError("--episodes must be positive, got -3")``."""


class RunError(RuntimeError):
    """A fault of the run's environment or inputs that the user can act on (exit code
    1), reported as its one-line message."""


class RunFolderError(RunError):
    """The results folder cannot be used: it is a file, lies under a file, is not
    writable, or holds results this run must not mix with."""


class ManifestMismatchError(RunFolderError):
    """The results folder holds results of another configuration (its manifest differs).

    Attributes: ``path`` (the folder), ``diffs`` ([(dotted field, old, new)]).
    """

    def __init__(self, message: str, path: str = "", diffs: Sequence[tuple] = ()):
        super().__init__(message)
        self.path = path
        self.diffs = list(diffs)


class RunWarning(UserWarning):
    """A fault the run worked around; one ``warning:`` line under :func:`run_cli`."""


def warn(message: str) -> None:
    """Emit a :class:`RunWarning` (one ``warning: <message>`` line under run_cli)."""
    warnings.warn(one_line(message), RunWarning, stacklevel=2)


# ---- message helpers ------------------------------------------------------------------
def one_line(text: str, limit: int = MAX_LINE) -> str:
    """``text`` with its whitespace (newlines included) collapsed, cut at ``limit``."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3].rstrip() + "..."


_MISSING = "<missing>"


def diff_fields(old, new, prefix: str = "") -> list[tuple[str, object, object]]:
    """Differences of two JSON-like documents -> [(dotted path, old, new)] in sorted path
    order; a key present on one side only has the value ``"<missing>"`` on the other."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new), key=str):
            out += diff_fields(old.get(k, _MISSING), new.get(k, _MISSING), f"{prefix}{k}.")
        return out
    return [] if old == new else [(prefix[:-1], old, new)]


def _short(v, limit: int = 40) -> str:
    s = v if v is _MISSING else repr(v)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def format_diffs(diffs: Sequence[tuple[str, object, object]], names=6, values=3) -> str:
    """``a.b (1 -> 2), c.d (...), e, f and 3 more``: at most ``names`` fields, the first
    ``values`` of them with their two values."""
    parts = [
        f"{path} ({_short(a)} -> {_short(b)})" if i < values else path
        for i, (path, a, b) in enumerate(diffs[:names])
    ]
    return ", ".join(parts) + (f" and {len(diffs) - names} more" if len(diffs) > names else "")


# ---- OS faults ------------------------------------------------------------------------
_ERRNO_IN_TEXT = re.compile(r"\[Errno (\d+)\][^:'\"]*(?::\s*'([^']+)')?")
# strerror phrases that wrapped errors (TensorStore, orbax) carry without an errno
_PHRASES = {
    e: os.strerror(e).lower()
    for e in (errno_lib.ENOSPC, errno_lib.EDQUOT, errno_lib.EROFS, errno_lib.EACCES)
}


def exception_chain(exc: BaseException) -> Iterator[BaseException]:
    """``exc``, then its ``__cause__`` / ``__context__``, and so on (each once)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)


def find_os_error(exc: BaseException) -> OSError | None:
    """The OS fault behind ``exc``: ``exc`` itself or an ``OSError`` (with an errno) in
    its cause chain, else one parsed from a message ("[Errno 28] ...", "No space left on
    device") -- TensorStore and orbax wrap disk faults in their own exceptions."""
    for e in exception_chain(exc):
        if isinstance(e, OSError) and e.errno:
            return e
    for e in exception_chain(exc):
        text = str(e)
        if m := _ERRNO_IN_TEXT.search(text):
            code = int(m.group(1))
            return OSError(code, os.strerror(code), m.group(2))  # filename None if not quoted
        low = text.lower()
        for code, phrase in _PHRASES.items():
            if phrase in low:
                return OSError(code, os.strerror(code))
    return None


def with_path(err: OSError, path: str, operation: str = "writing") -> OSError:
    """A copy of ``err`` (same errno, same subclass) naming ``path`` and what was being
    done (``error: no space left on device while writing <path>``); raise it ``from``
    ``err``. An OSError that already names a file keeps it."""
    if err.errno is None:
        return err
    new = OSError(err.errno, err.strerror or os.strerror(err.errno), err.filename or path)
    new.operation = operation if not err.filename or err.filename == path else None
    return new


def describe_os_error(err: OSError) -> str:
    """``no space left on device while writing out/metrics.json`` / ``permission denied:
    out/x``: the errno's meaning, then the path (and what was done to it, if known)."""
    if not err.errno:
        return one_line(str(err) or type(err).__name__)
    meaning = os.strerror(err.errno).lower()
    path, op = err.filename, getattr(err, "operation", None)
    if path is None:
        return meaning
    path = os.fsdecode(path) if isinstance(path, bytes) else str(path)
    if err.filename2 is not None:
        return f"{meaning}: {path} -> {err.filename2}"
    return f"{meaning} while {op} {path}" if op else f"{meaning}: {path}"


# ---- the wrapper ----------------------------------------------------------------------
def classify(exc: BaseException) -> tuple[int, str | None]:
    """(exit code, error line without ``error: ``) for ``exc``; line None = a bug, whose
    traceback is shown."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, "interrupted"
    message = one_line(str(exc) or type(exc).__name__)
    if isinstance(exc, RunError | FloatingPointError):
        return EXIT_FAULT, message
    os_err = find_os_error(exc)
    if os_err is not None:
        line = describe_os_error(os_err)
        if os_err is not exc and not isinstance(exc, OSError) and os_err.filename is None:
            line = f"{line} ({one_line(str(exc), 200)})"  # no path: the wrapper gives context
        return EXIT_FAULT, one_line(line)
    if isinstance(exc, OSError):
        return EXIT_FAULT, message
    if isinstance(exc, UsageError) or (isinstance(exc, ValueError) and _raised_by_us(exc)):
        return EXIT_USAGE, message
    return EXIT_FAULT, None


# modules whose ValueErrors are validation messages (a ValueError raised inside JAX, orbax
# or NumPy is more likely a bug and keeps its traceback)
OUR_MODULES = ("recapa_jax", "experiments", "benchmarks", "__main__")


def _ours(module: str) -> bool:
    return module.partition(".")[0] in OUR_MODULES


def _raised_by_us(exc: BaseException) -> bool:
    """A ValueError subclass of this project (ConfigError, LogFormatError, ...), or one
    whose innermost frame is this project's code."""
    if _ours(type(exc).__module__):
        return True
    frames = [frame for frame, _ in traceback.walk_tb(exc.__traceback__)]
    # never raised (constructed only): trust its class
    return not frames or _ours(frames[-1].f_globals.get("__name__", ""))


def _print_err(text: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        sys.stderr.write(text + "\n")
        sys.stderr.flush()


def _stdout_broken() -> bool:
    """Whether stdout is a pipe whose reader has gone (poll reports POLLERR)."""
    try:
        p = select.poll()
        p.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0))
    except (AttributeError, OSError, ValueError):
        return True  # cannot tell: a BrokenPipeError without a file is stdout's


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush does not fail again
    (the recipe of the Python docs, "Note on SIGPIPE")."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


@contextlib.contextmanager
def warning_lines():
    """While active, :class:`RunWarning` prints as one ``warning: <message>`` line."""
    original = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, RunWarning):
            _print_err(f"warning: {one_line(str(message))}")
        else:
            original(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():  # restores showwarning and the filters on exit
        warnings.simplefilter("always", RunWarning)
        warnings.showwarning = show
        yield


def run_cli(main: Callable[[list[str]], int | None], argv: Sequence[str] | None = None) -> int:
    """Run ``main(argv)`` and return the process exit code (see the module docstring).

    ``argv`` defaults to ``sys.argv[1:]``; ``--debug`` is removed from it. Use as
    ``sys.exit(run_cli(main))`` in ``if __name__ == "__main__":``. Results are the
    caller's to write before printing: on a broken stdout pipe the run stops quietly.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    argv = [a for a in argv if a != DEBUG_FLAG]
    try:
        with warning_lines():
            code = main(argv)
            with contextlib.suppress(AttributeError, ValueError):
                sys.stdout.flush()  # a broken pipe shows here, inside the handler
        return EXIT_OK if code is None else int(code)
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            return e.code or EXIT_OK
        _print_err(str(e.code))
        return EXIT_FAULT
    except BrokenPipeError as e:
        if e.filename is None and _stdout_broken():
            _silence_stdout()
            return EXIT_BROKEN_PIPE
        return _report(e, debug)
    except BaseException as e:  # noqa: BLE001 - the one place that turns faults into lines
        return _report(e, debug)


def _report(exc: BaseException, debug: bool) -> int:
    code, line = classify(exc)
    if line is None or debug:
        _print_err("".join(traceback.format_exception(exc)).rstrip())
    if line is not None:
        _print_err(f"error: {line}")
    return code
