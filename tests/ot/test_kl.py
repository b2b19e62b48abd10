"""KL alignment (Gaussian fit) against a NumPy float64 reference, masks, gradients, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.ot.kl import kl_alignment


def np_kl(x, y, a, b, var_floor=1e-4, symmetric=False, reduction="mean"):
    """Float64 KL(N_x || N_y) of diagonal Gaussians fitted to one weighted pair."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a / a.sum(), b / b.sum()
    mx, my = a @ x, b @ y
    vx = a @ (x - mx) ** 2 + var_floor
    vy = b @ (y - my) ** 2 + var_floor

    def kl(m1, v1, m2, v2):
        return 0.5 * (v1 / v2 + (m1 - m2) ** 2 / v2 - 1.0 + np.log(v2 / v1))

    k = kl(mx, vx, my, vy) + (kl(my, vy, mx, vx) if symmetric else 0.0)
    return k.mean() if reduction == "mean" else k.sum()


def clouds(seed, bsz=3, n=10, m=6, d=8):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(bsz, n, d))
    y = 0.5 * rng.normal(size=(bsz, m, d)) + 0.3
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    a = rng.uniform(0.1, 1.0, size=(bsz, n))
    b = rng.uniform(0.1, 1.0, size=(bsz, m))
    return tuple(jnp.asarray(v, jnp.float32) for v in (x, y, a, b))


_kl = jax.jit(kl_alignment, static_argnames=("symmetric", "reduction", "var_floor"))


@pytest.mark.parametrize("symmetric", [False, True])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_matches_float64_reference(symmetric, reduction):
    x, y, a, b = clouds(0)
    out = _kl(x, y, a, b, symmetric=symmetric, reduction=reduction)
    ref = np.array([np_kl(x[i], y[i], a[i], b[i], 1e-4, symmetric, reduction) for i in range(3)])
    assert out.shape == (3,)
    np.testing.assert_allclose(np.asarray(out, np.float64), ref, rtol=1e-5)


def test_properties_and_call_compatibility():
    x, y, a, b = clouds(1)
    # Accepts (and ignores) the Sinkhorn keywords, so it is a drop-in for the loss.
    out = kl_alignment(x, y, a, b, epsilon=0.05, num_iters=30)
    assert np.all(np.asarray(out) > 0)
    np.testing.assert_allclose(kl_alignment(x, x, a, a), 0.0, atol=1e-6)
    # weights are normalised; uniform by default
    np.testing.assert_allclose(kl_alignment(x, y, 5 * a, b), out, rtol=1e-5)
    np.testing.assert_allclose(
        kl_alignment(x, y), kl_alignment(x, y, jnp.ones_like(a), jnp.ones_like(b)), rtol=1e-6
    )
    # batch dimensions broadcast
    assert kl_alignment(x[None].repeat(2, 0), y).shape == (2, 3)


def test_masks_are_exact_and_gradients_finite():
    x, y, a, b = clouds(2)
    x_pad = jnp.concatenate([x, 10.0 * jnp.ones((3, 2, 8))], axis=1)
    a_pad = jnp.concatenate([a, jnp.zeros((3, 2))], axis=1)
    np.testing.assert_allclose(
        kl_alignment(x_pad, y, a_pad, b), kl_alignment(x, y, a, b), rtol=1e-5
    )
    grads = jax.grad(lambda x, a: jnp.sum(kl_alignment(x, y, a, b)), argnums=(0, 1))(x_pad, a_pad)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.max(jnp.abs(grads[0][:, -2:]))) == 0.0


def test_gradient_matches_finite_differences():
    x, y, a, b = clouds(3, bsz=1)
    gx, gy = jax.grad(lambda x, y: kl_alignment(x, y, a, b)[0], argnums=(0, 1))(x, y)
    rng = np.random.default_rng(4)
    dx, dy = rng.normal(size=x.shape), rng.normal(size=y.shape)
    h = 1e-6
    x64, y64 = np.asarray(x[0], np.float64), np.asarray(y[0], np.float64)
    fd = (
        np_kl(x64 + h * dx[0], y64 + h * dy[0], a[0], b[0])
        - np_kl(x64 - h * dx[0], y64 - h * dy[0], a[0], b[0])
    ) / (2 * h)
    got = float(np.sum(np.asarray(gx) * dx) + np.sum(np.asarray(gy) * dy))
    assert abs(got - fd) < 1e-3 * max(1.0, abs(fd))


def test_errors():
    x, y, a, b = clouds(5)
    with pytest.raises(ValueError, match="var_floor"):
        kl_alignment(x, y, var_floor=0.0)
    with pytest.raises(ValueError, match="reduction"):
        kl_alignment(x, y, reduction="max")
    with pytest.raises(ValueError, match="feature dimension"):
        kl_alignment(x, y[..., :3])
    with pytest.raises(ValueError, match="non-negative"):
        kl_alignment(x, y, -a)
