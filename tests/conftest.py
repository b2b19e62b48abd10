"""Shared pytest setup: a persistent JAX compilation cache for the whole suite.

Set before anything compiles, so that repeated test runs reuse compiled MJX
rollouts (tens of seconds each on a small CPU). Keep this file tiny.
"""

import os

import jax

_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".cache", "jax")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1)
