"""Input layer: step logs (JSONL / CSV readers, step tables), the metrics entry
points on tables and logs, and the command line (``python -m recapa_jax.metrics``).

Modules: :mod:`.readers` (files to NumPy columns), :mod:`.episodes` (step columns to
padded episode arrays), :mod:`.tables` (metrics from tables, logs, episode objects),
:mod:`.cli` (its output files through :mod:`recapa_jax.files`, the one
atomic writer).
"""
