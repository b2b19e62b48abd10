"""Estimator layer (NumPy only): error indicators and first-error times
(:mod:`.indicators`), EPR sufficient statistics and rates (:mod:`.epr`), PAC and the
summaries (:mod:`.pac`), the episode bootstrap (:mod:`.bootstrap`) and synthetic
Markov-chain logs with known values (:mod:`.simulate`)."""
