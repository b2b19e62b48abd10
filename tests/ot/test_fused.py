"""Fused Pallas Sinkhorn kernel: interpret mode on the CPU, compiled on a GPU.

The kernels are checked against a float64 NumPy log-domain Sinkhorn written here
(same iterates, same iteration count): values within 1e-4 relative for float32
inputs, on fresh random inputs of each shape class (padded n / m, masked points,
d not a multiple of the slice width), gradients against the autodiff reference at
convergence and against finite differences of the float64 value.

GPU-only tests (``-k gpu``) run the compiled Triton kernels; they are skipped on
the CPU.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.ot import fused as sf
from recapa_jax.ot.reference import (
    sinkhorn_divergence_reference,
    sinkhorn_potentials_reference,
)
from recapa_jax.ot.sinkhorn import resolve_impl, sinkhorn_divergence

ON_GPU = jax.default_backend() == "gpu"
gpu_only = pytest.mark.skipif(not ON_GPU, reason="needs a GPU backend")


def np_sinkhorn(x, y, a=None, b=None, *, eps, iters):
    """Float64 debiased Sinkhorn divergences ``[B]`` for ``x [B,n,d]``, ``y [B,m,d]``."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    bsz, n, _ = x.shape
    m = y.shape[1]
    a = np.full((bsz, n), 1.0 / n) if a is None else np.asarray(a, np.float64)
    b = np.full((bsz, m), 1.0 / m) if b is None else np.asarray(b, np.float64)
    a = a / a.sum(-1, keepdims=True)
    b = b / b.sum(-1, keepdims=True)
    with np.errstate(divide="ignore"):
        la, lb = np.log(a), np.log(b)

    def cost(u, v):  # float64: the expanded form loses nothing that matters here
        sq = (u * u).sum(-1)[:, :, None] + (v * v).sum(-1)[:, None, :]
        return np.maximum(sq - 2.0 * u @ v.transpose(0, 2, 1), 0.0)

    def nlse(v, axis):  # -eps * logsumexp(v / 1) along axis, v already divided by eps
        mx = v.max(axis=axis, keepdims=True)
        return -eps * (np.squeeze(mx, axis) + np.log(np.exp(v - mx).sum(axis)))

    cxy, cxx, cyy = cost(x, y), cost(x, x), cost(y, y)
    f, px = np.zeros((bsz, n)), np.zeros((bsz, n))
    g, py = np.zeros((bsz, m)), np.zeros((bsz, m))
    for _ in range(iters):
        g = nlse(la[:, :, None] + (f[:, :, None] - cxy) / eps, 1)
        f = nlse(lb[:, None, :] + (g[:, None, :] - cxy) / eps, 2)
        tx = nlse(la[:, None, :] + (px[:, None, :] - cxx) / eps, 2)
        ty = nlse(lb[:, None, :] + (py[:, None, :] - cyy) / eps, 2)
        px = np.where(a > 0, 0.5 * (px + tx), tx)
        py = np.where(b > 0, 0.5 * (py + ty), ty)
    return (a * (f - px)).sum(-1) + (b * (g - py)).sum(-1)


def clouds(seed, bsz, n, m, d, *, masked=0, clustered=False):
    rng = np.random.default_rng(seed)
    if clustered:
        c = rng.normal(size=(bsz, 3, d))
        x = c[:, rng.integers(0, 3, n)] + 0.05 * rng.normal(size=(bsz, n, d))
        y = -c[:, rng.integers(0, 3, m)] + 0.05 * rng.normal(size=(bsz, m, d))
    else:
        x = rng.normal(size=(bsz, n, d))
        y = rng.normal(size=(bsz, m, d)) / math.sqrt(d) + rng.normal(size=(bsz, 1, d)) * 0.3
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    a = rng.uniform(0.2, 1.0, size=(bsz, n))
    b = rng.uniform(0.2, 1.0, size=(bsz, m))
    if masked:
        a[:, -masked:] = 0.0
        x[:, -masked:] *= 3.0  # padded points far away must not matter
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return f32(x), f32(y), f32(a), f32(b)


def rel_err(out, ref):
    return float(np.max(np.abs(np.asarray(out, np.float64) - ref) / np.abs(ref)))


INTERPRET = {
    variant: sf.FusedConfig(variant=variant, interpret=not ON_GPU) for variant in ("scaling", "log")
}


# ----------------------------------------------------------------------------- interpret mode

# (n, m, d, masked): padded n and m, d not a multiple of block_d, masks.
SHAPES = [(20, 9, 40, 3), (16, 8, 64, 0), (33, 17, 24, 5)]


@pytest.mark.parametrize(
    "variant, shape",
    [("scaling", s) for s in SHAPES] + [("log", SHAPES[0])],
    ids=lambda v: v if isinstance(v, str) else "n{}m{}d{}k{}".format(*v),
)
def test_fused_matches_float64(variant, shape):
    n, m, d, masked = shape
    x, y, a, b = clouds(sum(shape), 3, n, m, d, masked=masked)
    eps, iters = 0.05, 25
    out = sf.sinkhorn_divergence_fused(
        x, y, a, b, epsilon=eps, num_iters=iters, config=INTERPRET[variant]
    )
    ref = np_sinkhorn(x, y, a, b, eps=eps, iters=iters)
    assert out.shape == (3,)
    assert rel_err(out, ref) < 1e-4


def test_fused_bf16_inputs_match_float64_of_rounded_inputs():
    x, y, a, b = clouds(11, 2, 24, 12, 48, masked=2)
    xb, yb = x.astype(jnp.bfloat16), y.astype(jnp.bfloat16)
    out = sf.sinkhorn_divergence_fused(
        xb, yb, a, b, epsilon=0.05, num_iters=20, config=INTERPRET["scaling"]
    )
    ref = np_sinkhorn(xb.astype(jnp.float32), yb.astype(jnp.float32), a, b, eps=0.05, iters=20)
    assert out.dtype == jnp.float32
    assert rel_err(out, ref) < 1e-4


@pytest.mark.parametrize("eps", [0.01, 0.003])
def test_scaling_variant_stable_for_small_epsilon(eps):
    # Clustered clouds: costs near 0 and near 4, i.e. exponents up to 4 / eps * log2(e).
    x, y, a, b = clouds(5, 2, 30, 12, 24, masked=4, clustered=True)
    out = sf.sinkhorn_divergence_fused(
        x, y, a, b, epsilon=eps, num_iters=60, config=INTERPRET["scaling"]
    )
    ref = np_sinkhorn(x, y, a, b, eps=eps, iters=60)
    assert np.all(np.isfinite(np.asarray(out)))
    assert rel_err(out, ref) < 1e-4


def test_fused_potentials_match_reference():
    x, y, a, b = clouds(3, 2, 20, 9, 40, masked=3)
    kw = dict(epsilon=0.05, num_iters=15)
    pf = sf.sinkhorn_potentials_fused(x, y, a, b, **kw, config=INTERPRET["scaling"])
    pr = sinkhorn_potentials_reference(x, y, a, b, **kw)
    for u, v in zip(pf, pr, strict=True):
        assert u.shape == v.shape
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), atol=2e-5)


def test_fused_gradients_match_reference_and_masks():
    x, y, a, b = clouds(7, 2, 20, 9, 40, masked=3)
    ct = jnp.array([1.0, -0.7])
    eps, iters = 0.2, 60  # converged: the envelope gradient is then the true one

    def loss(fn):
        return lambda x, y, a, b: jnp.sum(ct * fn(x, y, a, b, epsilon=eps, num_iters=iters))

    fused = lambda *z, **k: sf.sinkhorn_divergence_fused(*z, **k, config=INTERPRET["scaling"])
    gf = jax.grad(loss(fused), argnums=(0, 1, 2, 3))(x, y, a, b)
    gr = jax.grad(loss(sinkhorn_divergence_reference), argnums=(0, 1, 2, 3))(x, y, a, b)
    for u in gf:
        assert np.all(np.isfinite(np.asarray(u)))
    np.testing.assert_allclose(gf[0], gr[0], atol=2e-6)
    np.testing.assert_allclose(gf[1], gr[1], atol=2e-6)
    np.testing.assert_allclose(gf[3], gr[3], atol=2e-6)
    # weights: compare on the weighted points (a zero weight's derivative is one-sided)
    np.testing.assert_allclose(gf[2][:, :-3], gr[2][:, :-3], atol=2e-6)
    assert float(jnp.max(jnp.abs(gf[0][:, -3:]))) == 0.0


def test_fused_gradient_against_finite_differences():
    x, y, a, b = clouds(9, 1, 12, 7, 16)
    eps, iters = 0.2, 80
    rng = np.random.default_rng(0)
    dx = rng.normal(size=x.shape)
    dy = rng.normal(size=y.shape)
    gx, gy = jax.grad(
        lambda x, y: sf.sinkhorn_divergence_fused(
            x, y, a, b, epsilon=eps, num_iters=iters, config=INTERPRET["scaling"]
        )[0],
        argnums=(0, 1),
    )(x, y)
    h = 1e-5
    x64, y64 = np.asarray(x, np.float64), np.asarray(y, np.float64)
    fd = (
        np_sinkhorn(x64 + h * dx, y64 + h * dy, a, b, eps=eps, iters=iters)
        - np_sinkhorn(x64 - h * dx, y64 - h * dy, a, b, eps=eps, iters=iters)
    )[0] / (2 * h)
    directional = float(np.sum(np.asarray(gx) * dx) + np.sum(np.asarray(gy) * dy))
    assert abs(directional - fd) < 1e-4 * max(1.0, abs(fd))


def test_config_and_range_errors():
    with pytest.raises(ValueError, match="variant"):
        sf.FusedConfig(variant="fast")
    with pytest.raises(ValueError, match="block_d"):
        sf.FusedConfig(block_d=24)
    with pytest.raises(ValueError, match="absorb_every"):
        sf.FusedConfig(absorb_every=0)
    assert sf.fused_supported(64, 16, 256, jnp.float32)
    assert sf.fused_supported(100, 3, 7, jnp.bfloat16)
    assert not sf.fused_supported(200, 16, 256, jnp.float32)
    assert not sf.fused_supported(64, 16, 256, jnp.float16)
    x, y, _, _ = clouds(0, 1, 200, 8, 16)
    with pytest.raises(ValueError, match="range"):
        sf.sinkhorn_divergence_fused(x, y, epsilon=0.1, num_iters=3)
    with pytest.raises(ValueError, match="epsilon"):
        sf.sinkhorn_divergence_fused(x[:, :8], y, epsilon=0.0, num_iters=3)


def test_public_entry_point_can_force_fused():
    x, y, a, b = clouds(21, 2, 18, 10, 32, masked=2)
    out = sinkhorn_divergence(x, y, a, b, epsilon=0.05, num_iters=10, impl="fused")
    ref = np_sinkhorn(x, y, a, b, eps=0.05, iters=10)
    assert rel_err(out, ref) < 1e-4
    expected = "fused" if ON_GPU else "ott"
    assert resolve_impl("auto", 64, 16, 256, jnp.float32) == expected
    assert resolve_impl("auto", 256, 16, 256, jnp.float32) == "ott"


# ----------------------------------------------------------------------------- compiled, GPU

GPU_SHAPES = [(64, 16, 256, 0), (20, 9, 40, 3), (128, 64, 96, 7), (16, 8, 768, 0)]


@gpu_only
@pytest.mark.parametrize("dot_precision", ["tf32x3", "ieee"])
@pytest.mark.parametrize("variant", ["scaling", "log"])
@pytest.mark.parametrize("shape", GPU_SHAPES, ids=lambda s: "n{}m{}d{}k{}".format(*s))
def test_gpu_fused_matches_float64(shape, variant, dot_precision):
    n, m, d, masked = shape
    x, y, a, b = clouds(sum(shape) + len(variant), 16, n, m, d, masked=masked)
    cfg = sf.FusedConfig(variant=variant, dot_precision=dot_precision)
    for eps, iters in ((0.05, 50), (0.01, 80)):
        out = sf.sinkhorn_divergence_fused(x, y, a, b, epsilon=eps, num_iters=iters, config=cfg)
        ref = np_sinkhorn(x, y, a, b, eps=eps, iters=iters)
        assert rel_err(out, ref) < 1e-4, (eps, iters)


@gpu_only
@pytest.mark.parametrize("shape", GPU_SHAPES[:3], ids=lambda s: "n{}m{}d{}k{}".format(*s))
def test_gpu_fused_bf16(shape):
    n, m, d, masked = shape
    x, y, a, b = clouds(17, 16, n, m, d, masked=masked)
    xb, yb = x.astype(jnp.bfloat16), y.astype(jnp.bfloat16)
    out = sf.sinkhorn_divergence_fused(xb, yb, a, b, epsilon=0.05, num_iters=50)
    ref = np_sinkhorn(xb.astype(jnp.float32), yb.astype(jnp.float32), a, b, eps=0.05, iters=50)
    assert rel_err(out, ref) < 1e-4


@gpu_only
@pytest.mark.parametrize("shape", GPU_SHAPES[:3], ids=lambda s: "n{}m{}d{}k{}".format(*s))
def test_gpu_fused_gradients(shape):
    n, m, d, masked = shape
    x, y, a, b = clouds(23, 16, n, m, d, masked=masked)
    ct = jnp.linspace(-1.0, 1.0, 16)
    eps, iters = 0.1, 150

    def loss(fn):
        return lambda x, y, b: jnp.sum(ct * fn(x, y, a, b, epsilon=eps, num_iters=iters))

    gf = jax.grad(loss(sf.sinkhorn_divergence_fused), argnums=(0, 1, 2))(x, y, b)
    gr = jax.grad(loss(sinkhorn_divergence_reference), argnums=(0, 1, 2))(x, y, b)
    for u, v in zip(gf, gr, strict=True):
        scale = float(jnp.max(jnp.abs(v)))
        assert float(jnp.max(jnp.abs(u - v))) < 1e-3 * scale
    if masked:
        assert float(jnp.max(jnp.abs(gf[0][:, -masked:]))) == 0.0
