"""Counting traces of jitted functions: a compiled program that silently recompiles
(its argument shapes, dtypes or shardings changed) costs minutes on a small CPU, so the
train step and the rollout runner count their traces and refuse to exceed a limit."""

from __future__ import annotations

import functools


class RetraceError(AssertionError):
    """A jitted function of the training loop was traced more often than allowed."""


def count_traces(fn, limit: int, name: str):
    """Wrap ``fn`` (before jit) so that tracing it more than ``limit`` times raises.
    ``wrapped.trace_count()`` reports the count."""
    count = [0]

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        count[0] += 1
        if count[0] > limit:
            raise RetraceError(
                f"{name} traced {count[0]} times (limit {limit}): its argument shapes, "
                "dtypes or shardings changed between calls"
            )
        return fn(*args, **kwargs)

    wrapped.trace_count = lambda: count[0]
    return wrapped
