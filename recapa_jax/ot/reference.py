"""Plain log-domain JAX Sinkhorn divergence, and the input checks every Sinkhorn path shares.

* :func:`prepare_inputs`: argument checks, batch broadcasting and weight normalisation
  for the public entry point (:func:`recapa_jax.ot.sinkhorn.sinkhorn_divergence`), the
  OTT path and the fused kernel, so that all of them accept and reject the same inputs.
* :func:`sinkhorn_divergence_reference`: ``S_eps(mu, nu) = OT_eps(mu, nu) - 1/2
  OT_eps(mu, mu) - 1/2 OT_eps(nu, nu)`` written without a kernel: cost matrices
  materialised, ``num_iters`` log-sum-exp sweeps in a ``lax.scan``, gradients by
  reverse mode through the unrolled iterations.

The algorithm (the fused kernel computes the same iterates):

* standard-form potentials, plan ``P_ij = a_i b_j exp((f_i + g_j - C_ij) / eps)``;
* (x, y): alternating updates from ``f = 0``, ``g`` first (OTT-JAX's Gauss-Seidel order),
  ``g_j = -eps LSE_i(log a_i + (f_i - C_ij)/eps)``,
  ``f_i = -eps LSE_j(log b_j + (g_j - C_ij)/eps)``;
* (x, x) and (y, y): the averaged symmetric update of Feydy et al. (2019, eq. 25),
  ``p <- (p + T(p)) / 2``, ``T(p)_i = -eps LSE_j(log a_j + (p_j - C_ij)/eps)``, from
  ``p = 0``; a zero-weight point takes the plain ``p_i <- T(p)_i`` so that its
  extrapolated potential (read only by the gradient w.r.t. its weight) stays next to its
  fixed point;
* value ``<a, f - p_x> + <b, g - p_y>``.

A zero weight marks a padded point: its log-weight is -inf, so it is excluded exactly
and gets a zero gradient. Each problem needs one positive weight on each side.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "PreparedInputs",
    "prepare_inputs",
    "check_epsilon",
    "check_num_iters",
    "sqeuclidean_cost",
    "sinkhorn_divergence_reference",
    "sinkhorn_potentials_reference",
]


# Traced values (under jit / vmap / grad) cannot be checked for their contents.
_TRACER = getattr(jax.core, "Tracer", ())


class PreparedInputs(NamedTuple):
    """x [*batch, n, d], y [*batch, m, d] (one dtype), weights a [*batch, n], b [*batch, m]
    (float32, float64 for float64 inputs) summing to 1 per problem, the batch shape."""

    x: jax.Array
    y: jax.Array
    a: jax.Array
    b: jax.Array
    batch_shape: tuple[int, ...]


def check_epsilon(epsilon) -> float:
    """Return ``epsilon`` as a Python float; ValueError unless it is a concrete value > 0."""
    if isinstance(epsilon, _TRACER):
        raise ValueError(
            "epsilon must be a concrete positive number (it is static: the kernels are "
            f"compiled for it), got a traced value {epsilon!r}"
        )
    try:
        eps = float(epsilon)
    except (TypeError, ValueError) as err:
        raise ValueError(f"epsilon must be a positive number, got {epsilon!r}") from err
    if not np.isfinite(eps) or eps <= 0.0:
        raise ValueError(f"epsilon must be a finite number > 0, got {epsilon!r}")
    return eps


def check_num_iters(num_iters) -> int:
    """Return ``num_iters`` as int; ValueError unless it is an integer >= 1."""
    if isinstance(num_iters, bool) or not isinstance(num_iters, numbers.Integral) or num_iters < 1:
        raise ValueError(f"num_iters must be an integer >= 1, got {num_iters!r}")
    return int(num_iters)


def _weights(w, batch_shape: Sequence[int], size: int, name: str, dtype) -> jax.Array:
    if w is None:
        return jnp.full((*batch_shape, size), 1.0 / size, dtype)
    w = jnp.asarray(w)
    if w.ndim < 1 or w.shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}] matching the cloud, got {w.shape}")
    try:
        w = jnp.broadcast_to(w, (*batch_shape, size))
    except ValueError as err:
        raise ValueError(
            f"{name} with shape {w.shape} does not broadcast to the batch shape "
            f"{tuple(batch_shape)} + ({size},)"
        ) from err
    if not isinstance(w, _TRACER):
        wn = np.asarray(w)
        if np.any(wn < 0) or not np.all(np.isfinite(wn)):
            raise ValueError(f"{name} must be finite and non-negative, got min {wn.min()}")
        if np.any(wn.sum(-1) <= 0):
            raise ValueError(f"{name} must have a positive sum in every problem (all zero found)")
    w = w.astype(dtype)
    return w / jnp.sum(w, axis=-1, keepdims=True)


def prepare_inputs(x, y, a=None, b=None) -> PreparedInputs:
    """Check and broadcast ``(x [..., n, d], y [..., m, d], a [..., n] | None, b [..., m] |
    None)`` (leading dims broadcast; None = uniform) -> :class:`PreparedInputs`. ValueError
    on rank < 2, different ``d``, empty clouds, non-float dtypes, weights of the wrong
    shape, and (concrete weights only) negative or all-zero weights."""
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    if x.ndim < 2 or y.ndim < 2:
        raise ValueError(
            f"x and y must have shape [..., n, d] and [..., m, d], got {x.shape} and {y.shape}"
        )
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(
            f"x and y must share the feature dimension d, got x {x.shape} (d={x.shape[-1]}) "
            f"and y {y.shape} (d={y.shape[-1]})"
        )
    n, m, d = x.shape[-2], y.shape[-2], x.shape[-1]
    if n == 0 or m == 0 or d == 0:
        raise ValueError(f"empty point cloud: x {x.shape}, y {y.shape}")
    for name, arr in (("x", x), ("y", y)):
        if not jnp.issubdtype(arr.dtype, jnp.floating):
            raise ValueError(f"{name} must be a floating array, got dtype {arr.dtype}")
    try:
        batch_shape = tuple(jnp.broadcast_shapes(x.shape[:-2], y.shape[:-2]))
    except ValueError as err:
        raise ValueError(
            f"leading (batch) dimensions of x {x.shape[:-2]} and y {y.shape[:-2]} do not broadcast"
        ) from err
    dtype = jnp.promote_types(x.dtype, y.dtype)
    x = jnp.broadcast_to(x.astype(dtype), (*batch_shape, n, d))
    y = jnp.broadcast_to(y.astype(dtype), (*batch_shape, m, d))
    wdtype = jnp.float64 if dtype == jnp.float64 else jnp.float32
    a = _weights(a, batch_shape, n, "a", wdtype)
    b = _weights(b, batch_shape, m, "b", wdtype)
    return PreparedInputs(x, y, a, b, batch_shape)


def sqeuclidean_cost(x: jax.Array, y: jax.Array) -> jax.Array:
    """Squared Euclidean cost ``C_ij = |x_i - y_j|^2``, ``[n, d], [m, d] -> [n, m]``.

    Computed as ``|x|^2 + |y|^2 - 2 x.y`` (clamped at 0) with the matrix product at
    the highest precision, so that float32 results are not degraded by TF32.
    """
    xy = jnp.matmul(x, y.T, precision=jax.lax.Precision.HIGHEST)
    c = jnp.sum(x * x, -1)[:, None] + jnp.sum(y * y, -1)[None, :] - 2.0 * xy
    return jnp.maximum(c, 0.0)


def _safe_log(w: jax.Array) -> jax.Array:
    # log w with log 0 = -inf and a NaN-free gradient (double-where trick).
    pos = w > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, w, 1.0)), -jnp.inf)


def _potentials_single(x, y, a, b, eps: float, num_iters: int):
    compute = jnp.promote_types(x.dtype, jnp.float32)
    x = x.astype(compute)
    y = y.astype(compute)
    cxy = sqeuclidean_cost(x, y)
    cxx = sqeuclidean_cost(x, x)
    cyy = sqeuclidean_cost(y, y)
    la, lb = _safe_log(a.astype(compute)), _safe_log(b.astype(compute))

    def body(state, _):  # jax.nn.logsumexp: a stop-gradient max shift
        f, g, px, py = state
        g = -eps * jax.nn.logsumexp(la[:, None] + (f[:, None] - cxy) / eps, axis=0)
        f = -eps * jax.nn.logsumexp(lb[None, :] + (g[None, :] - cxy) / eps, axis=1)
        tx = -eps * jax.nn.logsumexp(la[None, :] + (px[None, :] - cxx) / eps, axis=1)
        ty = -eps * jax.nn.logsumexp(lb[None, :] + (py[None, :] - cyy) / eps, axis=1)
        px = jnp.where(a > 0, 0.5 * (px + tx), tx)
        py = jnp.where(b > 0, 0.5 * (py + ty), ty)
        return (f, g, px, py), None

    zn, zm = jnp.zeros(x.shape[0], compute), jnp.zeros(y.shape[0], compute)
    (f, g, px, py), _ = jax.lax.scan(body, (zn, zm, zn, zm), None, length=num_iters)
    return f, g, px, py


def _batched(single, x, y, a, b, epsilon, num_iters):
    """``single(x, y, a, b, eps, iters)`` on one problem, vmapped over the batch."""
    eps, iters = check_epsilon(epsilon), check_num_iters(num_iters)
    p = prepare_inputs(x, y, a, b)
    fn = lambda xx, yy, aa, bb: single(xx, yy, aa, bb, eps, iters)
    for _ in p.batch_shape:
        fn = jax.vmap(fn)
    return fn(p.x, p.y, p.a, p.b)


def sinkhorn_potentials_reference(x, y, a=None, b=None, *, epsilon, num_iters):
    """``(f [..., n], g [..., m], p_x [..., n], p_y [..., m])``: the standard-form
    potentials of the three problems after ``num_iters`` sweeps (arguments as
    :func:`sinkhorn_divergence_reference`)."""
    return _batched(_potentials_single, x, y, a, b, epsilon, num_iters)


def _divergence_single(x, y, a, b, eps: float, num_iters: int):
    f, g, px, py = _potentials_single(x, y, a, b, eps, num_iters)
    return jnp.sum(a * (f - px), -1) + jnp.sum(b * (g - py), -1)


def sinkhorn_divergence_reference(x, y, a=None, b=None, *, epsilon, num_iters):
    """Debiased Sinkhorn divergence by ``num_iters`` plain log-domain sweeps (a fixed
    count): x [..., n, d], y [..., m, d], a [..., n], b [..., m] (see
    :func:`prepare_inputs`), epsilon > 0 in units of the squared-Euclidean cost ->
    ``[...]`` (float32; float64 for float64 inputs), differentiable through the unrolled
    iterations."""
    return _batched(_divergence_single, x, y, a, b, epsilon, num_iters)
