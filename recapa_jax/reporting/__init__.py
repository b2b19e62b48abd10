"""Reporting: markdown tables, plots, and aggregation over seeds (the files themselves are
written by :mod:`recapa_jax.files`). One place for every entry point, one plotting
convention (:mod:`.plots`)."""
