"""Public Sinkhorn-divergence entry point (paper Section 3.3, eq. 2).

``sinkhorn_divergence(x, y, a, b, *, epsilon, num_iters)``: for every pair of clouds in a
batch, the debiased Sinkhorn divergence between ``mu = sum_i a_i delta_{x_i}`` (trajectory
tokens) and ``nu = sum_j b_j delta_{y_j}`` (prompt tokens)::

    L_sinkhorn(mu, nu) = OT_eps(mu, nu) - 1/2 OT_eps(mu, mu) - 1/2 OT_eps(nu, nu)

Choices (the same for every implementation):

* **Cost**: squared Euclidean; the encoders L2-normalise, so ``C = 2 - 2 cos`` in [0, 4].
* **epsilon** is absolute, in the cost's units (not OTT-JAX's default relative one):
  0.05 (the default) is 1/80 of the cost range, a sharp plan whose entropic bias is small
  against the spread of costs between unrelated tokens (about 2 +- 0.1 at d = 256).
  Smaller epsilon needs more iterations; the fused kernel is tested down to 0.003.
* **Iterations**: a fixed count (``min_iterations == max_iterations`` in OTT terms), never
  a threshold: under ``vmap`` a threshold-stopped loop runs until the slowest problem
  converges, and a fixed count compiles to a scan.
* **Weights**: uniform by default, non-negative, normalised to sum 1 per problem. A zero
  weight marks a padded point: excluded exactly from the value, zero position gradient,
  no NaN. (The derivative w.r.t. a weight that is exactly zero is one-sided; the
  implementations return different finite numbers there.)
* **Differentiation**: the envelope (Danskin) gradient at the computed potentials (each
  problem's plan held fixed, ``-1/2`` for the symmetric ones): OTT's default implicit
  mode with ``use_danskin`` (no linear solve), the fused kernel's custom VJP. Exact at
  convergence, no memory per iteration; ``impl="reference"`` unrolls the iterations
  instead (the gradient of the truncated iterate).

Implementations (``impl=``): ``"auto"`` (``"fused"`` on a GPU backend when the shapes and
dtype are in the kernel's range, :func:`~recapa_jax.ot.fused.fused_supported`, else
``"ott"``); ``"ott"`` (OTT-JAX ``sinkhorn_divergence`` on a ``PointCloud``, ``min ==
max == inner iterations == num_iters``, vmapped); ``"reference"``
(:mod:`recapa_jax.ot.reference`); ``"fused"`` (the Pallas kernel,
:mod:`recapa_jax.ot.fused`; Pallas interpret mode on CPU, for tests).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from ott.geometry import costs, pointcloud
from ott.tools import sinkhorn_divergence as ott_sinkhorn_divergence

from recapa_jax.ot.fused import FusedConfig, fused_supported, sinkhorn_divergence_fused
from recapa_jax.ot.reference import (
    check_epsilon,
    check_num_iters,
    prepare_inputs,
    sinkhorn_divergence_reference,
)

__all__ = ["IMPLS", "sinkhorn_divergence", "sinkhorn_divergence_ott", "resolve_impl"]

IMPLS = ("auto", "ott", "reference", "fused")


def _on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def resolve_impl(impl: str, n: int, m: int, d: int, dtype) -> str:
    """``"ott"``, ``"reference"`` or ``"fused"``: what ``impl`` means for clouds of ``n``,
    ``m`` points in ``d`` dims."""
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    if impl != "auto":
        return impl
    return "fused" if _on_gpu() and fused_supported(n, m, d, dtype) else "ott"


def _ott_single(x, y, a, b, eps: float, num_iters: int | None, threshold: float | None):
    if num_iters is None:  # OTT's stopping rule
        solve_kwargs = {} if threshold is None else {"threshold": threshold}
    else:  # exactly num_iters (the scan runs max // inner outer steps)
        n = num_iters
        solve_kwargs = dict(min_iterations=n, max_iterations=n, inner_iterations=n)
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
    """The divergences ``[...]`` through OTT-JAX, vmapped over the batch (arguments as
    :func:`sinkhorn_divergence`); ``num_iters=None`` keeps OTT's threshold stopping (at
    most 2000 iterations, ``threshold`` its tolerance)."""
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
    af, bf = p.a.reshape(bsz, n), p.b.reshape(bsz, m)
    af, bf = jnp.where(af > 0, af, 0.0), jnp.where(bf > 0, bf, 0.0)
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

    x [..., n, d] (float32, bfloat16 or float64), y [..., m, d] (leading dims broadcast,
    e.g. ``[K, N, n, d]`` candidates against ``[N, m, d]`` prompts); a [..., n], b [..., m]
    non-negative weights (0 = padded point; None = uniform); epsilon > 0 (concrete: it is
    compiled in); num_iters >= 1; impl and fused_config: module docstring. Returns
    ``[...]`` float32 (float64 for float64 inputs on the OTT / reference paths). ValueError
    on bad shapes or weights (:func:`~recapa_jax.ot.reference.prepare_inputs`), epsilon or
    num_iters, an unknown impl, or ``impl="fused"`` out of the kernel's range.
    """
    eps = check_epsilon(epsilon)
    iters = check_num_iters(num_iters)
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
    return sinkhorn_divergence_fused(x, y, a, b, epsilon=eps, num_iters=iters, config=cfg)
