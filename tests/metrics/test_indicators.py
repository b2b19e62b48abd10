"""Input validation, first-error times, context encoding."""

import subprocess
import sys

import numpy as np
import pytest

from recapa_jax.metrics import (
    as_error_matrix,
    encode_context,
    error_propagation,
    first_error_times,
    pad_ragged,
    remaining_horizon,
)


def test_first_error_times_and_remaining_horizon():
    e = np.array([[0, 0, 1, 1], [0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    L = np.array([4, 4, 4, 3])  # ep3's error is padding
    t0 = first_error_times(e, L)
    np.testing.assert_array_equal(t0, [2, -1, 0, -1])
    np.testing.assert_array_equal(remaining_horizon(t0, L), [1, -1, 3, -1])


def test_pad_ragged_round_trip():
    seqs = [[0, 1], [1, 0, 0], []]
    e, L = pad_ragged(seqs)
    assert e.shape == (3, 3)
    np.testing.assert_array_equal(L, [2, 3, 0])
    np.testing.assert_array_equal(first_error_times(e, L), [1, 0, -1])


@pytest.mark.parametrize(
    "errors, kwargs, match",
    [
        ([[0, 1], [1, 0, 0]], {}, "ragged"),
        (np.array([[0, 2, 0]]), {}, r"errors\[0, 1\] = 2 is not binary"),
        (np.array([[0, 0.5]]), {}, "not binary"),
        (np.array([[0, np.nan]]), {}, "not binary"),
        (np.array([0, 1, 0]), {}, "expected \\[E, T\\]"),
        (np.array([["a", "b"]]), {}, "numeric or boolean"),
        (np.zeros((2, 3)), {"lengths": [1, 4]}, r"lengths\[1\] = 4 is outside"),
        (np.zeros((2, 3)), {"lengths": [1]}, "one per episode"),
        (np.zeros((2, 3)), {"lengths": [1.5, 2]}, "integers"),
        (np.zeros((1, 3)), {"mask": [[True, False, True]]}, "not a prefix"),
        (np.zeros((1, 3)), {"mask": [[True, True]]}, "mask has shape"),
        (np.zeros((1, 3)), {"lengths": [3], "mask": [[1, 1, 1]]}, "not both"),
    ],
)
def test_bad_error_arrays(errors, kwargs, match):
    with pytest.raises(ValueError, match=match):
        as_error_matrix(errors, **kwargs)


def test_empty_arrays_are_rejected():
    with pytest.raises(ValueError, match="no episodes or no steps"):
        error_propagation(np.zeros((0, 5)), n_resamples=0)
    with pytest.raises(ValueError, match="no episodes or no steps"):
        error_propagation(np.zeros((3, 0)), n_resamples=0)


def test_padding_is_ignored():
    e = np.array([[0, 1, 7.0], [1, np.nan, np.nan]])
    m, L = as_error_matrix(e, lengths=[2, 1])
    assert m.dtype == bool and not m[0, 2] and not m[1, 1]


def test_encode_context_per_episode_and_per_step():
    L = np.array([2, 3])
    c = encode_context(np.array(["pick", "heat"]), L, 3, name="family")
    np.testing.assert_array_equal(c, [[1, 1, -1], [0, 0, 0]])
    s = encode_context(np.array([[5, 6, 99], [6, 6, 7]]), L, 3, name="subgoal")
    np.testing.assert_array_equal(s, [[0, 1, -1], [1, 1, 2]])
    h = encode_context(np.array([3, 12]), L, 3, name="horizon", bins=[5, 10])
    np.testing.assert_array_equal(h[:, 0], [0, 1])
    with pytest.raises(ValueError, match="expected \\(2,\\) or \\(2, 3\\)"):
        encode_context(np.zeros(5), L, 3, name="x")
    with pytest.raises(ValueError, match="strictly increasing"):
        encode_context(np.array([1, 2]), L, 3, name="h", bins=[5, 5])


def test_context_shape_mismatch_is_named():
    e = np.zeros((3, 4), dtype=bool)
    e[0, 1] = True
    with pytest.raises(ValueError, match="context 'subgoal'"):
        error_propagation(e, subgoal=np.zeros((2, 4)), n_resamples=0)
    with pytest.raises(ValueError, match="latent has shape"):
        error_propagation(e, latent=np.zeros((3, 4)), n_resamples=0)


def test_package_imports_no_jax():
    code = (
        "import sys; import recapa_jax.metrics as m; import recapa_jax.metrics.io.cli; "
        "assert 'jax' not in sys.modules, 'jax imported'; "
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported eagerly'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
