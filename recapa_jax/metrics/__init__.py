"""Error-propagation metrics of the ReCAPA paper: EPR and PAC (NumPy; pyarrow reads the logs).

Standalone: nothing here imports JAX, so the metrics run on anyone's step-level error
logs (an LLM agent's ALFWorld logs, say). Entry points: :func:`metrics_from_arrays`
(padded ``errors [E, T]`` per level with ``lengths [E]`` and optional context; settings
in a :class:`MetricsOptions`), :func:`metrics_from_log` / :func:`metrics_from_steps`
(JSONL / CSV logs, step tables), :func:`compare`, :func:`group_metrics`,
:func:`matching_robustness`, :func:`plot_curves` and the aggregates over training seeds
(:func:`rate_over_seeds`, :func:`paired_difference`, :func:`metrics_over_seeds`); the
CLI is ``python -m recapa_jax.metrics LOG`` (``--help`` lists every option).

Layers: :mod:`.estimators` (indicators, EPR, PAC, bootstrap, simulation), :mod:`.io`
(log readers, step tables, CLI), :mod:`.reporting` (result objects and JSON,
comparisons, groups, robustness, seeds, plots); :mod:`.options` holds the settings.
"""

from .arrays import error_propagation, injected_case_times_from_arrays, metrics_from_arrays
from .estimators.bootstrap import bootstrap_weights, percentile_ci
from .estimators.indicators import (
    CensoringReport,
    CensoringWarning,
    as_error_matrix,
    censoring_guard,
    encode_context,
    first_error_times,
    pad_ragged,
    remaining_horizon,
)
from .estimators.pac import (
    PAC_MIN_CASES,
    PAC_MIN_ERRORS,
    auc_epr,
    auc_pac,
    least_squares_slope,
    pac_ratio,
    pac_slope,
    pac_support,
)
from .estimators.simulate import (
    markov_case_rate,
    markov_control_rate,
    markov_epr,
    simulate_markov_errors,
)
from .io.episodes import DEFAULT_COLUMNS, EpisodeTable, read_log, steps_to_episodes
from .io.readers import LogFormatError
from .io.tables import (
    injected_case_times,
    metrics_from_episodes,
    metrics_from_log,
    metrics_from_steps,
)
from .options import DEFAULT_WINDOWS, MetricsOptions, OptionError, parse_lags
from .reporting.compare import Comparison, compare
from .reporting.curves import plot_curves
from .reporting.estimates import FORMAT, Estimate, LevelResult, MetricsResult
from .reporting.groups import GroupedResult, group_metrics
from .reporting.over_seeds import (
    SeedAggregate,
    metrics_over_seeds,
    paired_difference,
    rate_over_seeds,
)
from .reporting.robustness import RobustnessReport, matching_robustness

__all__ = [
    "DEFAULT_COLUMNS",
    "DEFAULT_WINDOWS",
    "FORMAT",
    "PAC_MIN_CASES",
    "PAC_MIN_ERRORS",
    "CensoringReport",
    "CensoringWarning",
    "Comparison",
    "EpisodeTable",
    "Estimate",
    "GroupedResult",
    "LevelResult",
    "LogFormatError",
    "MetricsOptions",
    "MetricsResult",
    "OptionError",
    "RobustnessReport",
    "SeedAggregate",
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
    "injected_case_times_from_arrays",
    "least_squares_slope",
    "markov_case_rate",
    "markov_control_rate",
    "markov_epr",
    "matching_robustness",
    "metrics_from_arrays",
    "metrics_from_episodes",
    "metrics_from_log",
    "metrics_from_steps",
    "metrics_over_seeds",
    "pac_ratio",
    "pac_slope",
    "pac_support",
    "pad_ragged",
    "paired_difference",
    "parse_lags",
    "percentile_ci",
    "plot_curves",
    "rate_over_seeds",
    "read_log",
    "remaining_horizon",
    "simulate_markov_errors",
    "steps_to_episodes",
]
