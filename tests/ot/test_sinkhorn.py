"""Public Sinkhorn-divergence entry point: OTT and reference paths on the CPU.

Checked against a float64 log-domain Sinkhorn written in this file and against
OTT-JAX's own defaults; gradients against finite differences of the float64
value; masks, weights, broadcasting and the argument errors.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ott.geometry import pointcloud
from ott.tools import sinkhorn_divergence as ott_sd

from recapa_jax.ot.reference import (
    prepare_inputs,
    sinkhorn_divergence_reference,
)
from recapa_jax.ot.sinkhorn import (
    resolve_impl,
    sinkhorn_divergence,
    sinkhorn_divergence_ott,
)

EPS = 0.05


def f64_sinkhorn(x, y, a, b, eps, iters):
    """Float64 log-domain debiased Sinkhorn divergence of one pair ``[n,d], [m,d]``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a / a.sum(), b / b.sum()
    with np.errstate(divide="ignore"):
        la, lb = np.log(a), np.log(b)
    c = lambda u, v: ((u[:, None, :] - v[None, :, :]) ** 2).sum(-1)
    cxy, cxx, cyy = c(x, y), c(x, x), c(y, y)

    def smin(v, axis):  # -eps * log sum exp(v), v in units of 1 / eps
        mx = v.max(axis=axis, keepdims=True)
        return -eps * (np.squeeze(mx, axis) + np.log(np.exp(v - mx).sum(axis)))

    f, px, g, py = np.zeros(len(x)), np.zeros(len(x)), np.zeros(len(y)), np.zeros(len(y))
    for _ in range(iters):
        g = smin(la[:, None] + (f[:, None] - cxy) / eps, 0)
        f = smin(lb[None, :] + (g[None, :] - cxy) / eps, 1)
        tx = smin(la[None, :] + (px[None, :] - cxx) / eps, 1)
        ty = smin(lb[None, :] + (py[None, :] - cyy) / eps, 1)
        px = np.where(a > 0, 0.5 * (px + tx), tx)
        py = np.where(b > 0, 0.5 * (py + ty), ty)
    return float(np.sum(a * (f - px)) + np.sum(b * (g - py)))


def f64_batch(x, y, a, b, eps, iters):
    return np.array([f64_sinkhorn(x[i], y[i], a[i], b[i], eps, iters) for i in range(x.shape[0])])


def problem(seed, bsz=3, n=12, m=7, d=16, masked=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(bsz, n, d))
    y = rng.normal(size=(bsz, m, d)) + 0.4 * rng.normal(size=(bsz, 1, d))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    a = rng.uniform(0.1, 1.0, size=(bsz, n))
    b = rng.uniform(0.1, 1.0, size=(bsz, m))
    if masked:
        a[:, -masked:] = 0.0
    return tuple(jnp.asarray(v, jnp.float32) for v in (x, y, a, b))


def rel(out, ref):
    return float(np.max(np.abs(np.asarray(out, np.float64) - ref) / np.abs(ref)))


_ott = jax.jit(
    lambda x, y, a, b: sinkhorn_divergence(x, y, a, b, epsilon=EPS, num_iters=300, impl="ott")
)
_ref = jax.jit(
    lambda x, y, a, b: sinkhorn_divergence(x, y, a, b, epsilon=EPS, num_iters=60, impl="reference")
)


@pytest.mark.parametrize("shape", [(12, 7, 16, 0), (20, 5, 8, 4), (6, 17, 33, 2)])
def test_reference_matches_float64_same_iterations(shape):
    n, m, d, masked = shape
    x, y, a, b = problem(sum(shape), n=n, m=m, d=d, masked=masked)
    out = _ref(x, y, a, b)
    assert out.shape == (3,) and out.dtype == jnp.float32
    assert rel(out, f64_batch(x, y, a, b, EPS, 60)) < 1e-4


@pytest.mark.parametrize("shape", [(12, 7, 16, 0), (20, 5, 8, 4)])
def test_ott_fixed_iterations_match_float64(shape):
    # At 300 iterations these problems have converged, where OTT's slightly
    # different iterates (initialisation, symmetric momentum) agree with ours.
    n, m, d, masked = shape
    x, y, a, b = problem(10 + sum(shape), n=n, m=m, d=d, masked=masked)
    assert rel(_ott(x, y, a, b), f64_batch(x, y, a, b, EPS, 400)) < 1e-4


def test_agrees_with_ott_defaults():
    x, y, a, b = problem(4)
    ours = _ott(x, y, a, b)
    ref = _ref(x, y, a, b)

    def raw(x, y, a, b):  # OTT's own defaults: threshold 1e-3, relative-free epsilon given
        div, out = ott_sd.sinkhorn_divergence(
            pointcloud.PointCloud, x, y, a=a / a.sum(), b=b / b.sum(), epsilon=EPS
        )
        return div

    defaults = jax.jit(jax.vmap(raw))(x, y, a, b)
    wrapper = jax.jit(lambda *z: sinkhorn_divergence_ott(*z, epsilon=EPS, num_iters=None))(
        x, y, a, b
    )
    np.testing.assert_allclose(wrapper, defaults, rtol=1e-6)
    # OTT's defaults stop at a marginal error of 1e-3.
    np.testing.assert_allclose(ours, defaults, rtol=2e-3)
    np.testing.assert_allclose(ref, defaults, rtol=2e-3)
    assert rel(defaults, f64_batch(x, y, a, b, EPS, 400)) < 2e-3


def test_ott_runs_exactly_num_iters():
    x, y, _, _ = problem(9, bsz=1)
    kw = dict(min_iterations=7, max_iterations=7, inner_iterations=7)
    n_iters = jax.jit(
        lambda x, y: (
            ott_sd.sinkhorn_divergence(pointcloud.PointCloud, x, y, epsilon=EPS, solve_kwargs=kw)[
                1
            ].n_iters
        )
    )(x[0], y[0])
    assert [int(k) for k in n_iters] == [7, 7, 7]


@pytest.mark.parametrize("impl", ["ott", "reference"])
def test_gradient_matches_finite_differences(impl):
    x, y, a, b = problem(7, bsz=1, n=8, m=5, d=6)
    iters = 200
    fn = lambda x, y: sinkhorn_divergence(x, y, a, b, epsilon=0.1, num_iters=iters, impl=impl)[0]
    gx, gy = jax.jit(jax.grad(fn, argnums=(0, 1)))(x, y)
    rng = np.random.default_rng(1)
    dx, dy = rng.normal(size=x.shape), rng.normal(size=y.shape)
    x64, y64 = np.asarray(x[0], np.float64), np.asarray(y[0], np.float64)
    h = 1e-5
    fd = (
        f64_sinkhorn(x64 + h * dx[0], y64 + h * dy[0], a[0], b[0], 0.1, iters)
        - f64_sinkhorn(x64 - h * dx[0], y64 - h * dy[0], a[0], b[0], 0.1, iters)
    ) / (2 * h)
    got = float(np.sum(np.asarray(gx) * dx) + np.sum(np.asarray(gy) * dy))
    assert abs(got - fd) < 1e-4 * max(1.0, abs(fd))


@pytest.mark.parametrize("impl", ["ott", "reference"])
def test_masks_are_exact(impl):
    # A masked (zero-weight) point anywhere gives the unpadded problem's value,
    # a zero position gradient and no NaN anywhere.
    x, y, a, b = problem(3, bsz=2, n=10, m=6, d=8)
    rng = np.random.default_rng(2)
    x_pad = jnp.concatenate([x, jnp.asarray(rng.normal(size=(2, 3, 8)) * 5, jnp.float32)], 1)
    a_pad = jnp.concatenate([a, jnp.zeros((2, 3))], 1)
    y_pad = jnp.concatenate([jnp.asarray(rng.normal(size=(2, 2, 8)), jnp.float32), y], 1)
    b_pad = jnp.concatenate([jnp.zeros((2, 2)), b], 1)
    fn = lambda x, y, a, b: sinkhorn_divergence(x, y, a, b, epsilon=EPS, num_iters=60, impl=impl)
    value_and_grad = jax.jit(jax.value_and_grad(lambda *z: jnp.sum(fn(*z)), argnums=(0, 1, 2, 3)))
    base = jax.jit(fn)(x, y, a, b)
    padded = jax.jit(fn)(x_pad, y_pad, a_pad, b_pad)
    np.testing.assert_allclose(np.asarray(padded), np.asarray(base), rtol=1e-5)
    _, grads = value_and_grad(x_pad, y_pad, a_pad, b_pad)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.max(jnp.abs(grads[0][:, -3:]))) == 0.0
    assert float(jnp.max(jnp.abs(grads[1][:, :2]))) == 0.0


def test_weights_are_normalised_and_default_uniform():
    x, y, a, b = problem(5)
    np.testing.assert_allclose(_ref(x, y, 3.0 * a, b), _ref(x, y, a, b), rtol=1e-5)
    uni = sinkhorn_divergence(x, y, epsilon=EPS, num_iters=60, impl="reference")
    ones = _ref(x, y, jnp.ones_like(a), jnp.ones_like(b))
    np.testing.assert_allclose(uni, ones, rtol=1e-6)


def test_batch_dimensions_broadcast():
    rng = np.random.default_rng(8)
    x = jnp.asarray(rng.normal(size=(2, 3, 9, 5)), jnp.float32)  # [K, N, n, d]
    y = jnp.asarray(rng.normal(size=(3, 4, 5)), jnp.float32)  # [N, m, d]
    out = jax.jit(
        lambda x, y: sinkhorn_divergence(x, y, epsilon=0.5, num_iters=20, impl="reference")
    )(x, y)
    assert out.shape == (2, 3)
    single = sinkhorn_divergence(x[1, 2], y[2], epsilon=0.5, num_iters=20, impl="reference")
    assert single.shape == ()
    np.testing.assert_allclose(out[1, 2], single, rtol=1e-6)


def test_auto_uses_ott_on_cpu_and_vmaps():
    if jax.default_backend() != "cpu":
        pytest.skip("CPU dispatch only")
    assert resolve_impl("auto", 64, 16, 256, jnp.float32) == "ott"
    x, y, a, b = problem(6)
    auto = jax.jit(jax.vmap(lambda u, v: sinkhorn_divergence(u, v, epsilon=EPS, num_iters=300)))
    auto = auto(x, y)
    np.testing.assert_allclose(auto, _ott(x, y, jnp.ones_like(a), jnp.ones_like(b)), rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(epsilon=0.0, num_iters=5), "epsilon"),
        (dict(epsilon=-1.0, num_iters=5), "epsilon"),
        (dict(epsilon=float("nan"), num_iters=5), "epsilon"),
        (dict(epsilon=0.1, num_iters=0), "num_iters"),
        (dict(epsilon=0.1, num_iters=2.5), "num_iters"),
        (dict(epsilon=0.1, num_iters=5, impl="cuda"), "impl"),
    ],
)
def test_argument_errors(kwargs, match):
    x, y, _, _ = problem(0)
    with pytest.raises(ValueError, match=match):
        sinkhorn_divergence(x, y, **kwargs)


def test_shape_errors():
    x, y, a, b = problem(0)
    kw = dict(epsilon=0.1, num_iters=3)
    with pytest.raises(ValueError, match="feature dimension"):
        sinkhorn_divergence(x, y[..., :5], **kw)
    with pytest.raises(ValueError, match=r"\[\.\.\., n, d\]"):
        sinkhorn_divergence(x[0, 0], y, **kw)
    with pytest.raises(ValueError, match="broadcast"):
        sinkhorn_divergence(x, y[:2], **kw)
    with pytest.raises(ValueError, match="a must have shape"):
        sinkhorn_divergence(x, y, a[..., :4], **kw)
    with pytest.raises(ValueError, match="non-negative"):
        sinkhorn_divergence(x, y, -a, **kw)
    with pytest.raises(ValueError, match="positive sum"):
        sinkhorn_divergence(x, y, None, jnp.zeros_like(b), **kw)
    with pytest.raises(ValueError, match="floating"):
        prepare_inputs(jnp.ones((3, 2), jnp.int32), jnp.ones((2, 2)))


def test_epsilon_scale_documented_range():
    # Unit-norm embeddings: every squared distance lies in [0, 4].
    x, y, _, _ = problem(1, n=30, m=30, d=4)
    cxy = ((x[:, :, None] - y[:, None]) ** 2).sum(-1)
    assert float(cxy.min()) >= 0.0 and float(cxy.max()) <= 4.0 + 1e-5
    # the divergence is non-negative and vanishes for identical clouds
    same = sinkhorn_divergence(x, x, epsilon=EPS, num_iters=60, impl="reference")
    np.testing.assert_allclose(same, 0.0, atol=1e-5)
    assert math.isfinite(float(sinkhorn_divergence_reference(x, y, epsilon=EPS, num_iters=5)[0]))
