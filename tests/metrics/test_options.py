"""MetricsOptions: normalisation, validation with messages that name the value."""

import dataclasses

import numpy as np
import pytest

from recapa_jax.metrics import (
    MetricsOptions,
    OptionError,
    error_propagation,
    metrics_from_arrays,
    metrics_from_log,
)


def test_defaults_and_normalisation():
    o = MetricsOptions()
    assert o.lags == tuple(range(1, 11)) and o.windows == (3, 5)
    assert o.slope_range == (1, 10) and o.max_lag == 10
    assert (o.pac_min_cases, o.pac_min_errors, o.n_resamples, o.confidence) == (20, 5, 1000, 0.95)
    o = MetricsOptions(k="2..4", windows=[5, 3, 3], match_on="family+subgoal_id", pac_range=[2, 6])
    assert o.lags == (2, 3, 4) and o.windows == (3, 5)
    assert o.match_on == ("category", "subgoal")
    assert o.max_lag == 6
    assert MetricsOptions(windows=()).windows == () and MetricsOptions(windows=None).windows == ()
    assert MetricsOptions(k=[5, 1]).lags == (1, 5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.k = 3
    d = o.to_dict()
    assert d["k"] == [2, 3, 4] and d["match_on"] == ["category", "subgoal"]
    assert o.replace(seed=3).seed == 3 and o.replace(seed=3).lags == o.lags


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(k=0), r"k: the largest lag must be >= 1; got k=0"),
        (dict(k="x"), r"cannot read lags from 'x'"),
        (dict(windows="3,a"), r"windows:"),
        (dict(windows=[0]), r"windows: lags must be positive integers; got 0"),
        (dict(estimator="fancy"), r"estimator must be one of .* got 'fancy'"),
        (dict(match_on=("colour",)), r"unknown matching key 'colour'"),
        (dict(ipcw_strata="t0,room"), r"unknown IPCW stratum key 'room'"),
        (dict(pac_range=(3, 2)), r"1 <= lo < hi; got \(3, 2\)"),
        (dict(pac_range="x"), r"pac_range must be \(lo, hi\)"),
        (dict(pac_eps=-1.0), r"pac_eps must be >= 0; got -1.0"),
        (dict(pac_eps=float("nan")), r"pac_eps must be >= 0; got nan"),
        (dict(confidence=1.5), r"confidence must be in \(0, 1\); got 1.5"),
        (dict(censoring_quantile=0), r"censoring_quantile must be in \(0, 1\)"),
        (dict(n_resamples=-1), r"n_resamples must be >= 0; got -1"),
        (dict(n_resamples=2.5), r"n_resamples must be an integer; got 2.5"),
        (dict(seed=-2), r"seed must be >= 0; got -2"),
        (dict(ipcw="yes"), r"ipcw must be True or False; got 'yes'"),
        (dict(metric="manhattan"), r"metric must be 'euclidean' or 'cosine'; got 'manhattan'"),
        (dict(horizon_bins=[5, 2]), r"horizon_bins must be strictly increasing; got \[5.0, 2.0\]"),
        (dict(n_neighbors=0), r"n_neighbors must be >= 1; got 0"),
        (dict(estimator="simple", match_on="subgoal"), r"estimator='matched' only"),
    ],
)
def test_bad_values_are_named(kwargs, match):
    with pytest.raises(OptionError, match=match):
        MetricsOptions(**kwargs)


def test_unknown_setting_and_context_errors():
    with pytest.raises(TypeError, match=r"unknown metrics option\(s\) \['resamples'\]"):
        MetricsOptions().replace(resamples=10)
    with pytest.raises(TypeError, match="unknown metrics option"):
        error_propagation(np.zeros((2, 3)), resamples=10)
    e = np.zeros((3, 4), dtype=bool)
    with pytest.raises(OptionError, match="no 'subgoal' context was given"):
        metrics_from_arrays({"a": e}, options=MetricsOptions(match_on="subgoal"))
    with pytest.raises(ValueError, match="options must be a MetricsOptions"):
        metrics_from_arrays({"a": e}, options={"k": 3})


def test_options_are_checked_before_the_log_is_read(tmp_path):
    missing = tmp_path / "never-read.jsonl"
    with pytest.raises(OptionError, match="confidence"):
        metrics_from_log(missing, confidence=2.0)
    with pytest.raises(OptionError, match="cases must be"):
        metrics_from_log(missing, cases="some")


def test_keyword_options_equal_an_options_object():
    rng = np.random.default_rng(0)
    e = rng.random((200, 15)) < 0.2
    a = error_propagation(e, k=3, n_resamples=30, seed=4, warn=False)
    b = error_propagation(e, options=MetricsOptions(k=3, n_resamples=30, seed=4, warn=False))
    c = error_propagation(e, options=MetricsOptions(k=9, n_resamples=30, warn=False), k=3, seed=4)
    assert a.to_dict() == b.to_dict() == c.to_dict()
