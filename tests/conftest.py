"""Shared pytest setup: JAX's persistent compilation cache for the whole suite (the
user-level folder of :mod:`recapa_jax.compile_cache`, shared by every clone on the
machine), enabled before anything compiles; and the grouping of tests over xdist
workers. Keep this file tiny."""

import pytest

from recapa_jax import compile_cache

compile_cache.enable()


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """With ``--dist loadgroup`` (pyproject), a test without an explicit
    ``xdist_group`` runs on the worker of the rest of its file, and every test of the
    training suite's session-wide default run shares one worker: module and session
    fixtures (environments, models, a trained run) are then built once per suite run
    instead of once per worker, which is most of a cold run's duplicated compile time."""
    for item in items:
        if item.get_closest_marker("xdist_group"):
            continue
        fixtures = getattr(item, "fixturenames", ())
        group = "default_run" if "default_run" in fixtures else item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))
