"""Shared pytest setup: JAX's persistent compilation cache for the whole suite (the
user-level folder of :mod:`recapa_jax.compile_cache`, shared by every clone on the
machine), enabled before anything compiles. Keep this file tiny."""

from recapa_jax import compile_cache

compile_cache.enable()
