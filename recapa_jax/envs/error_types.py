"""The paper's four error types of hard negatives (Appendix "Hard Negative Generation"):
the kind ids every suite's generator returns as ``neg_kind`` (the MJX suite's in
:mod:`recapa_jax.data.negatives`, BabyAI's in :mod:`recapa_jax.envs.babyai.negatives`)."""

ACTION_ERROR, TIMING_ERROR, LOGIC_ERROR, SEQUENCE_ERROR = range(4)
KINDS = ("action_error", "timing_error", "logic_error", "sequence_error")
NUM_KINDS = len(KINDS)
NO_ERROR = -1  # no corruption possible (the window is returned unchanged)
