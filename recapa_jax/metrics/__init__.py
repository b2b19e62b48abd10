"""Error-propagation metrics of the ReCAPA paper: EPR and PAC (NumPy only).

Standalone: nothing here imports JAX, so the metrics run on anyone's
step-level error logs (an LLM agent's ALFWorld logs, say).

- Arrays: :func:`metrics_from_arrays` (every level at once, shared bootstrap)
  and :func:`error_propagation` (one level) over ``errors [E, T]`` with
  ``lengths [E]`` (or a mask) and optional context (``subgoal``, ``horizon``,
  ``category``, ``latent``).
- Step tables and logs: :func:`metrics_from_steps` (dict of per-step columns),
  :func:`metrics_from_log` (JSONL / CSV), :func:`read_log`,
  :func:`metrics_from_episodes` (an ``Episodes``-like object).
- Analyses: :func:`compare` (difference and relative reduction between models),
  :func:`group_metrics` (per family / horizon / task length),
  :func:`matching_robustness` (across matching choices), :func:`plot_curves`.
- CLI: ``python -m recapa_jax.metrics LOG [--level ...] [--k 1..10] [--json OUT]
  [--plot OUT.png] [--compare OTHER_LOG]``.

Definitions: :mod:`.epr` (cases, controls, IPCW, matching), :mod:`.pac`
(both PAC definitions), :mod:`.indicators` (first errors, censoring guard),
:mod:`.bootstrap`; JSON layout: :mod:`.results`.
"""

from .analysis import (
    Comparison,
    GroupedResult,
    RobustnessReport,
    compare,
    group_metrics,
    matching_robustness,
)
from .api import DEFAULT_WINDOWS, error_propagation, metrics_from_arrays, parse_lags
from .bootstrap import bootstrap_weights, percentile_ci
from .indicators import (
    CensoringReport,
    CensoringWarning,
    as_error_matrix,
    censoring_guard,
    encode_context,
    first_error_times,
    pad_ragged,
    remaining_horizon,
)
from .logs import DEFAULT_COLUMNS, EpisodeTable, read_log, steps_to_episodes
from .pac import auc_epr, auc_pac, least_squares_slope, pac_ratio, pac_slope
from .plotting import plot_curves
from .results import FORMAT, Estimate, LevelResult, MetricsResult
from .simulate import (
    markov_case_rate,
    markov_control_rate,
    markov_epr,
    simulate_markov_errors,
)
from .tables import (
    injected_case_times,
    metrics_from_episodes,
    metrics_from_log,
    metrics_from_steps,
)

__all__ = [
    "DEFAULT_COLUMNS",
    "DEFAULT_WINDOWS",
    "FORMAT",
    "CensoringReport",
    "CensoringWarning",
    "Comparison",
    "EpisodeTable",
    "Estimate",
    "GroupedResult",
    "LevelResult",
    "MetricsResult",
    "RobustnessReport",
    "as_error_matrix",
    "auc_epr",
    "auc_pac",
    "bootstrap_weights",
    "censoring_guard",
    "compare",
    "encode_context",
    "error_propagation",
    "first_error_times",
    "group_metrics",
    "injected_case_times",
    "least_squares_slope",
    "markov_case_rate",
    "markov_control_rate",
    "markov_epr",
    "matching_robustness",
    "metrics_from_arrays",
    "metrics_from_episodes",
    "metrics_from_log",
    "metrics_from_steps",
    "pac_ratio",
    "pac_slope",
    "pad_ragged",
    "parse_lags",
    "percentile_ci",
    "plot_curves",
    "read_log",
    "remaining_horizon",
    "simulate_markov_errors",
    "steps_to_episodes",
]
