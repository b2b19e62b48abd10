"""Plain log-domain JAX Sinkhorn divergence (the "straightforward" variant).

This module holds two things used by every Sinkhorn path of the project:

* ``prepare_inputs``: the argument checks, batch broadcasting and weight
  normalisation shared by the public entry point
  (:func:`recapa_jax.ot.sinkhorn.sinkhorn_divergence`), the OTT path and the
  fused GPU kernel, so that all of them accept and reject the same inputs.
* ``sinkhorn_divergence_reference``: a direct log-domain implementation of the
  debiased Sinkhorn divergence of the paper (Section 3.3, eq. 2)::

      S_eps(mu, nu) = OT_eps(mu, nu) - 1/2 OT_eps(mu, mu) - 1/2 OT_eps(nu, nu)

  written the way one would write it without a kernel: cost matrices
  materialised, ``num_iters`` log-sum-exp sweeps in a ``lax.scan``, gradients by
  reverse-mode differentiation through the unrolled iterations.

The algorithm (the fused kernel computes exactly the same iterates, see
``sinkhorn_fused``):

* potentials are in the "standard" form, the transport plan being
  ``P_ij = a_i b_j exp((f_i + g_j - C_ij) / eps)``;
* (x, y) problem: alternating updates from ``f = 0``, ``g`` first, then ``f``
  (the Gauss-Seidel order OTT-JAX uses),
  ``g_j = -eps LSE_i(log a_i + (f_i - C_ij)/eps)``,
  ``f_i = -eps LSE_j(log b_j + (g_j - C_ij)/eps)``;
* (x, x) and (y, y) problems: the symmetric averaged update of Feydy et al.
  (2019, eq. 25), ``p <- (p + T(p)) / 2`` with
  ``T(p)_i = -eps LSE_j(log a_j + (p_j - C_ij)/eps)``, from ``p = 0``
  (OTT-JAX runs the same map as parallel updates with momentum 0.5); a
  zero-weight point, which influences nothing, takes the plain c-transform
  ``p_i <- T(p)_i`` instead, so that its (extrapolated) potential, used only by
  the gradient w.r.t. its weight, starts and stays next to its fixed point;
* value ``<a, f - p_x> + <b, g - p_y>``, i.e. ``OT_eps(mu, nu) = <a,f> + <b,g>``
  and ``OT_eps(mu, mu) = 2 <a, p_x>``.

Weights: ``a``/``b`` are non-negative and are normalised to sum 1 per problem;
a zero weight marks a padded point, which then has no influence on the value
(it is excluded exactly: its log-weight is -inf) and receives a zero gradient.
Each problem needs at least one positive weight on each side.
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
    """Validated, broadcast inputs of one Sinkhorn-divergence call.

    Attributes:
      x: ``[*batch, n, d]`` first cloud (input dtype kept).
      y: ``[*batch, m, d]`` second cloud (same dtype as ``x``).
      a: ``[*batch, n]`` weights of ``x``, float32 (float64 for float64 inputs),
        normalised to sum 1 over ``n``.
      b: ``[*batch, m]`` weights of ``y``, normalised likewise.
      batch_shape: the broadcast leading shape ``batch``.
    """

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
    if isinstance(num_iters, bool) or not isinstance(num_iters, numbers.Integral):
        raise ValueError(f"num_iters must be an integer >= 1, got {num_iters!r}")
    if num_iters < 1:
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
    """Check and broadcast the arguments of a Sinkhorn-divergence call.

    Args:
      x: ``[..., n, d]`` first point cloud (the trajectory tokens).
      y: ``[..., m, d]`` second point cloud (the prompt tokens); the leading
        dimensions of ``x`` and ``y`` broadcast against each other.
      a: optional ``[..., n]`` non-negative weights (zero = padded point).
      b: optional ``[..., m]`` non-negative weights.

    Returns:
      :class:`PreparedInputs` with weights normalised to sum 1 per problem.

    Raises:
      ValueError: on rank < 2, mismatched feature dimension ``d``, empty clouds,
        non-floating dtypes, weights of the wrong shape, negative weights or
        all-zero weights (the last two only for concrete weights).
    """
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


def _lse(v: jax.Array, axis: int) -> jax.Array:
    # Log-sum-exp with a stop-gradient shift; every row has a finite entry.
    mx = jax.lax.stop_gradient(jnp.max(v, axis=axis, keepdims=True))
    return jnp.squeeze(mx, axis) + jnp.log(jnp.sum(jnp.exp(v - mx), axis=axis))


def _potentials_single(x, y, a, b, eps: float, num_iters: int):
    compute = jnp.promote_types(x.dtype, jnp.float32)
    x = x.astype(compute)
    y = y.astype(compute)
    cxy = sqeuclidean_cost(x, y)
    cxx = sqeuclidean_cost(x, x)
    cyy = sqeuclidean_cost(y, y)
    la, lb = _safe_log(a.astype(compute)), _safe_log(b.astype(compute))

    def body(state, _):
        f, g, px, py = state
        g = -eps * _lse(la[:, None] + (f[:, None] - cxy) / eps, axis=0)
        f = -eps * _lse(lb[None, :] + (g[None, :] - cxy) / eps, axis=1)
        tx = -eps * _lse(la[None, :] + (px[None, :] - cxx) / eps, axis=1)
        ty = -eps * _lse(lb[None, :] + (py[None, :] - cyy) / eps, axis=1)
        px = jnp.where(a > 0, 0.5 * (px + tx), tx)
        py = jnp.where(b > 0, 0.5 * (py + ty), ty)
        return (f, g, px, py), None

    n, m = x.shape[0], y.shape[0]
    init = (
        jnp.zeros(n, compute),
        jnp.zeros(m, compute),
        jnp.zeros(n, compute),
        jnp.zeros(m, compute),
    )
    (f, g, px, py), _ = jax.lax.scan(body, init, None, length=num_iters)
    return f, g, px, py


def _value_from_potentials(a, b, f, g, px, py):
    return jnp.sum(a * (f - px), -1) + jnp.sum(b * (g - py), -1)


def sinkhorn_potentials_reference(x, y, a=None, b=None, *, epsilon, num_iters):
    """Dual potentials of the three problems after ``num_iters`` log-domain sweeps.

    Args:
      x: ``[..., n, d]``; y: ``[..., m, d]``; a: ``[..., n]`` or None;
      b: ``[..., m]`` or None (see :func:`prepare_inputs`).
      epsilon: entropic regularisation (> 0), in units of the cost.
      num_iters: number of Sinkhorn sweeps (>= 1).

    Returns:
      ``(f, g, p_x, p_y)`` of shapes ``[..., n], [..., m], [..., n], [..., m]``
      (standard-form potentials, see the module docstring).
    """
    eps = check_epsilon(epsilon)
    iters = check_num_iters(num_iters)
    p = prepare_inputs(x, y, a, b)
    fn = lambda xx, yy, aa, bb: _potentials_single(xx, yy, aa, bb, eps, iters)
    for _ in p.batch_shape:
        fn = jax.vmap(fn)
    return fn(p.x, p.y, p.a, p.b)


def sinkhorn_divergence_reference(x, y, a=None, b=None, *, epsilon, num_iters):
    """Debiased Sinkhorn divergence by plain log-domain iterations.

    Args:
      x: ``[..., n, d]`` first cloud; y: ``[..., m, d]`` second cloud (leading
        dimensions broadcast).
      a: optional ``[..., n]`` non-negative weights; b: optional ``[..., m]``.
      epsilon: entropic regularisation (> 0), in units of the squared-Euclidean cost.
      num_iters: number of Sinkhorn sweeps (>= 1); a fixed count, no stopping rule.

    Returns:
      ``[...]`` divergences (float32, or float64 for float64 inputs).
      Differentiable by autodiff through the unrolled iterations.
    """
    eps = check_epsilon(epsilon)
    iters = check_num_iters(num_iters)
    p = prepare_inputs(x, y, a, b)

    def single(xx, yy, aa, bb):
        f, g, px, py = _potentials_single(xx, yy, aa, bb, eps, iters)
        return _value_from_potentials(aa, bb, f, g, px, py)

    fn = single
    for _ in p.batch_shape:
        fn = jax.vmap(fn)
    return fn(p.x, p.y, p.a, p.b)
