"""Input layer: step logs to NumPy columns (:mod:`.readers`) and to padded episode arrays
(:mod:`.episodes`), the metrics of tables, logs and episode objects (:mod:`.tables`), and
the command line (:mod:`.cli`, ``python -m recapa_jax.metrics``)."""
