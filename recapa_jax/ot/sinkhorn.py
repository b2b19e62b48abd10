"""Public Sinkhorn-divergence entry point (paper Section 3.3, eq. 2).

``sinkhorn_divergence(x, y, a, b, *, epsilon, num_iters)`` computes, for every
pair of clouds in a batch, the debiased Sinkhorn divergence between the
trajectory-token distribution ``mu = sum_i a_i delta_{x_i}`` and the prompt-token
distribution ``nu = sum_j b_j delta_{y_j}``::

    L_sinkhorn(mu, nu) = OT_eps(mu, nu) - 1/2 OT_eps(mu, mu) - 1/2 OT_eps(nu, nu)

Choices (the same for every implementation behind the entry point):

* **Cost**: squared Euclidean, ``C_ij = |x_i - y_j|^2``. The project's encoders
  L2-normalise their embeddings, so ``C = 2 - 2 cos(x_i, y_j)`` lies in
  ``[0, 4]``.
* **epsilon** is absolute, in the units of that cost (no rescaling by the cost's
  mean or std, unlike OTT-JAX's default relative epsilon). With costs in
  ``[0, 4]``, ``epsilon = 0.05`` (the project default) is 1/80 of the cost range:
  a sharp transport plan, whose entropic bias is small against the spread of
  costs between unrelated tokens (about 2 +- 0.1 at d = 256). Smaller epsilon
  needs more iterations; the fused kernel is tested down to 0.003.
* **Iterations**: a fixed count ``num_iters`` (``min_iterations ==
  max_iterations`` in OTT terms), never a threshold: under ``vmap`` a
  threshold-stopped while-loop runs until the slowest problem of the batch
  converges, and a fixed count compiles to a scan (or the kernel's loop).
* **Weights**: ``a``, ``b`` default to uniform; they must be non-negative and
  are normalised to sum 1 per problem. A zero weight marks a padded point: it is
  excluded exactly from the value, its position gets a zero gradient, and no NaN
  appears in value or gradients. (The derivative w.r.t. a weight that is exactly
  zero is one-sided and not a meaningful quantity; implementations return
  different finite numbers there.)
* **Differentiation**: the envelope (Danskin) gradient at the computed
  potentials: ``dS/dC`` is the transport plan of each of the three problems
  (``-1/2`` for the symmetric ones) held fixed. The OTT path gets it from OTT's
  default mode (implicit differentiation, whose ``use_danskin`` stops the
  gradient through the potentials in the objective, so no linear system is
  solved); the fused path implements it in its custom VJP. It is exact at
  convergence and costs no memory per iteration; unrolling through the
  iterations (what ``impl="reference"`` does) stores every iterate and returns
  the gradient of the truncated iterate instead.

Implementations (``impl=``):

* ``"auto"`` (default): ``"fused"`` on a GPU backend when the shapes and dtype
  are in the kernel's range (:func:`~recapa_jax.ot.fused.fused_supported`),
  otherwise ``"ott"``.
* ``"ott"``: OTT-JAX ``ott.tools.sinkhorn_divergence`` on a ``PointCloud``
  geometry, ``min_iterations == max_iterations == inner_iterations == num_iters``,
  vmapped over the batch.
* ``"reference"``: the plain log-domain JAX implementation
  (:mod:`recapa_jax.ot.reference`).
* ``"fused"``: the Pallas kernel (:mod:`recapa_jax.ot.fused`); on a
  CPU backend it runs in Pallas interpret mode (slow; for tests).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from ott.geometry import costs, pointcloud
from ott.tools import sinkhorn_divergence as ott_sinkhorn_divergence

from recapa_jax.ot import fused as sinkhorn_fused
from recapa_jax.ot.fused import FusedConfig, fused_supported
from recapa_jax.ot.reference import (
    check_epsilon,
    check_num_iters,
    prepare_inputs,
    sinkhorn_divergence_reference,
)

__all__ = [
    "IMPLS",
    "sinkhorn_divergence",
    "sinkhorn_divergence_ott",
    "resolve_impl",
]

IMPLS = ("auto", "ott", "reference", "fused")


def _on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def resolve_impl(impl: str, n: int, m: int, d: int, dtype) -> str:
    """Which implementation ``impl`` means for clouds of ``n``, ``m`` points in ``d`` dims.

    Returns one of ``"ott"``, ``"reference"``, ``"fused"``.
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    if impl != "auto":
        return impl
    return "fused" if _on_gpu() and fused_supported(n, m, d, dtype) else "ott"


def _ott_single(x, y, a, b, eps: float, num_iters: int | None, threshold: float | None):
    if num_iters is None:
        solve_kwargs = {} if threshold is None else {"threshold": threshold}
    else:
        solve_kwargs = {
            "min_iterations": num_iters,
            "max_iterations": num_iters,
            "inner_iterations": num_iters,  # the scan runs max // inner outer steps
        }
    div, _ = ott_sinkhorn_divergence.sinkhorn_divergence(
        pointcloud.PointCloud,
        x,
        y,
        a=a,
        b=b,
        cost_fn=costs.SqEuclidean(),
        epsilon=eps,
        solve_kwargs=solve_kwargs,
    )
    return div


def sinkhorn_divergence_ott(x, y, a=None, b=None, *, epsilon, num_iters=None, threshold=None):
    """Debiased Sinkhorn divergence through OTT-JAX, vmapped over the batch.

    Args:
      x: ``[..., n, d]``; y: ``[..., m, d]``; a: ``[..., n]`` or None;
        b: ``[..., m]`` or None (see :func:`sinkhorn_divergence`).
      epsilon: absolute entropic regularisation (> 0).
      num_iters: fixed iteration count (``min == max == inner iterations``); None
        keeps OTT's defaults (threshold stopping, at most 2000 iterations).
      threshold: OTT's stopping threshold, only with ``num_iters=None``.

    Returns:
      ``[...]`` divergences.
    """
    eps = check_epsilon(epsilon)
    iters = None if num_iters is None else check_num_iters(num_iters)
    p = prepare_inputs(x, y, a, b)
    n, d = p.x.shape[-2:]
    m = p.y.shape[-2]
    bsz = math.prod(p.batch_shape)
    compute = jnp.promote_types(p.x.dtype, jnp.float32)
    xf = p.x.reshape(bsz, n, d).astype(compute)
    yf = p.y.reshape(bsz, m, d).astype(compute)
    # OTT's gradient w.r.t. a zero weight is NaN (log 0 inside); the select below
    # drops that cotangent, so masked weights get 0 and everything else stays exact.
    af = p.a.reshape(bsz, n)
    bf = p.b.reshape(bsz, m)
    af = jnp.where(af > 0, af, 0.0)
    bf = jnp.where(bf > 0, bf, 0.0)
    out = jax.vmap(lambda *z: _ott_single(*z, eps, iters, threshold))(xf, yf, af, bf)
    return out.reshape(p.batch_shape)


def sinkhorn_divergence(
    x,
    y,
    a=None,
    b=None,
    *,
    epsilon,
    num_iters,
    impl: str = "auto",
    fused_config: FusedConfig | None = None,
):
    """Batched debiased Sinkhorn divergence ``S_eps(mu, nu)`` (paper eq. 2).

    Args:
      x: ``[..., n, d]`` first clouds (trajectory tokens), float32, bfloat16 or
        float64.
      y: ``[..., m, d]`` second clouds (prompt tokens); leading dimensions of x
        and y broadcast (e.g. ``[K, N, n, d]`` candidates against ``[N, m, d]``
        prompts).
      a: optional ``[..., n]`` non-negative weights of x (0 = padded point),
        normalised to sum 1 per problem; uniform if None.
      b: optional ``[..., m]`` weights of y, likewise.
      epsilon: absolute entropic regularisation in units of the squared
        Euclidean cost (> 0, a concrete number: it is compiled in).
      num_iters: fixed number of Sinkhorn iterations (>= 1).
      impl: ``"auto"`` | ``"ott"`` | ``"reference"`` | ``"fused"`` (module docstring).
      fused_config: optional :class:`~recapa_jax.ot.fused.FusedConfig`
        for the fused path.

    Returns:
      ``[...]`` divergences (the broadcast batch shape), float32 (float64 for
      float64 inputs on the OTT / reference paths).

    Raises:
      ValueError: bad shapes (rank < 2, different ``d``, non-broadcasting batch
        dimensions, weights of the wrong shape), ``epsilon <= 0``,
        ``num_iters < 1``, an unknown ``impl``, or ``impl="fused"`` with a shape
        out of the kernel's range.
    """
    eps = check_epsilon(epsilon)
    iters = check_num_iters(num_iters)
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    if x.ndim < 2 or y.ndim < 2:
        raise ValueError(
            f"x and y must have shape [..., n, d] and [..., m, d], got {x.shape} and {y.shape}"
        )
    dtype = jnp.promote_types(x.dtype, y.dtype)
    chosen = resolve_impl(impl, x.shape[-2], y.shape[-2], x.shape[-1], dtype)
    if chosen == "ott":
        return sinkhorn_divergence_ott(x, y, a, b, epsilon=eps, num_iters=iters)
    if chosen == "reference":
        return sinkhorn_divergence_reference(x, y, a, b, epsilon=eps, num_iters=iters)
    cfg = FusedConfig() if fused_config is None else fused_config
    if not _on_gpu() and not cfg.interpret:
        cfg = dataclasses.replace(cfg, interpret=True)
    return sinkhorn_fused.sinkhorn_divergence_fused(
        x, y, a, b, epsilon=eps, num_iters=iters, config=cfg
    )
