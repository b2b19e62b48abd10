"""Fused batched debiased Sinkhorn divergence: a Pallas (Triton) GPU kernel + custom VJP.

Regime: many small problems (B pairs of clouds, n, m <= 128 points). A general solver
re-reads each cost matrix from memory at every iteration and launches several small
kernels per iteration; here one Triton program handles one pair and keeps everything
on-chip:

1. **Costs, once**: the scaled tiles ``K = C * log2(e) / eps`` of the (x, y), (x, x) and
   (y, y) problems, accumulated in registers from ``block_d``-wide slices with
   tensor-core dots (3xTF32 for float32: float32-accurate; bf16 products with float32
   accumulation for bf16), ``C = |x|^2 + |y|^2 - 2 x.y``.
2. **All iterations in one in-kernel loop**, exactly the iterates of
   :mod:`recapa_jax.ot.reference`, base 2, in one of two variants. ``"log"``: every sweep
   a log-sum-exp over each tile (robust for any epsilon; one ``exp2`` per tile entry per
   iteration bounds it). ``"scaling"`` (default): the first sweep in the log domain, whose
   potentials are then *absorbed* into Gibbs kernels ``Kt_ij = 2^(alpha_i + beta_j -
   K_ij)``; the sweeps continue as matrix-vector products on scalings (``v = 1 / (Kt^T (a
   u))``, ``u = 1 / (Kt (b v))``, ``w = sqrt(w / (Kt_xx (a w)))``), re-absorbed into the
   potentials every ``absorb_every`` sweeps (stabilised scaling, Schmitzer 2019): the same
   iterates in exact arithmetic at about 1/8 of the issue slots. After a log sweep the
   scalings are bounded by the weight ratios and re-absorption keeps them so, which makes
   this safe for small epsilon too (tested down to 0.01 on costs in [0, 4]).
3. **Outputs**: the potentials ``f, g, p_x, p_y`` ([B, n], [B, m], [B, n], [B, m]); the
   divergence ``<a, f - p_x> + <b, g - p_y>`` is formed outside the kernel.

Gradient (custom VJP): the envelope (Danskin) gradient at the fixed point. With the plans
``P = a b^T exp((f + g - C)/eps)``, ``P_xx``, ``P_yy`` held fixed, ``dS/dC_xy = P``,
``dS/dC_xx = -P_xx / 2``, ``dS/dC_yy = -P_yy / 2``; for the squared Euclidean cost::

    dS/dx_i = 2 [ x_i (r_i - rxx_i) - (P y)_i + (P_xx x)_i ]
    dS/dy_j = 2 [ y_j (c_j - ryy_j) - (P^T x)_j + (P_yy y)_j ]

(``r, c``: row / column sums of P; ``rxx, ryy``: row sums of the symmetric plans), and
``dS/da_i = f_i - p_x,i``, ``dS/db_j = g_j - p_y,j`` (the dual objective's constants
cancel between the three terms; the weights' normalisation is differentiated outside). A
second kernel recomputes the tiles and plans from the saved potentials (one ``exp2`` per
entry, no iterations) and writes the gradients slice by slice. Exact at convergence; at a
finite ``num_iters`` the gradient with the potentials frozen, like OTT-JAX's default
(``use_danskin``). Not valid for second derivatives.

Masks: a zero weight marks a padded point: its log-weight is a large negative sentinel,
so it weighs nothing in any sum (exact value), its row / column of every plan is exactly
0 (zero position gradient, no NaN), and its potential is the finite extrapolated one
(finite weight gradient). The wrapper pads n and m to powers of two >= 16 and d to a
multiple of ``block_d`` with such masked zero points (Triton's power-of-two tiles).

Range: padded n, m <= 128 (the three tiles live in registers), float32 or bfloat16.
Outside it :func:`fused_supported` is False and the public entry point falls back to
OTT-JAX. On CPU the kernels run in Pallas interpret mode (the tests).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from recapa_jax.ot.reference import check_epsilon, check_num_iters, prepare_inputs

try:  # the Triton backend of Pallas (present in jaxlib builds for GPU and CPU)
    from jax.experimental.pallas import triton as _pl_triton
except ImportError:  # pragma: no cover - depends on the installed jax
    _pl_triton = None

__all__ = [
    "FusedConfig",
    "MAX_POINTS",
    "fused_supported",
    "sinkhorn_divergence_fused",
    "sinkhorn_potentials_fused",
]

LOG2E = 1.4426950408889634
_NEG = -1.0e30  # log2-weight of a padded point: 2^(_NEG + anything finite) == 0
_MAX_EXPONENT = 100.0  # clamp of Gibbs-kernel exponents (only padded entries can get near it)
MAX_POINTS = 128  # largest padded n or m the register-resident tiles support
_SUPPORTED_DTYPES = (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16))


@dataclasses.dataclass(frozen=True)
class FusedConfig:
    """Static knobs of the fused kernels (all change the compiled code).

    Attributes:
      variant: ``"scaling"`` (stabilised scaling sweeps, default) or ``"log"``.
      absorb_every: sweeps between re-absorptions in the scaling variant (>= 1).
      block_d: width of the feature slices streamed through the dots (power of 2, >= 16).
      num_warps: Triton warps per program; None picks from the tile size.
      dot_precision: ``"tf32x3"`` (float32-accurate on tensor cores) or ``"ieee"``
        (plain float32 FMA) for float32 inputs; bf16 inputs always use bf16 dots.
      interpret: run the kernels in Pallas interpret mode (CPU testing).
    """

    variant: str = "scaling"
    absorb_every: int = 10
    block_d: int = 32
    num_warps: int | None = None
    dot_precision: str = "tf32x3"
    interpret: bool = False

    def __post_init__(self):
        if self.variant not in ("scaling", "log"):
            raise ValueError(f"variant must be 'scaling' or 'log', got {self.variant!r}")
        if self.absorb_every < 1:
            raise ValueError(f"absorb_every must be >= 1, got {self.absorb_every}")
        if self.block_d < 16 or self.block_d & (self.block_d - 1):
            raise ValueError(f"block_d must be a power of two >= 16, got {self.block_d}")
        if self.dot_precision not in ("tf32x3", "ieee"):
            raise ValueError(
                f"dot_precision must be 'tf32x3' or 'ieee', got {self.dot_precision!r}"
            )
        if self.num_warps is not None and self.num_warps not in (1, 2, 4, 8, 16):
            raise ValueError(f"num_warps must be one of 1, 2, 4, 8, 16, got {self.num_warps}")


def _pad_points(k: int) -> int:
    return max(16, 1 << (k - 1).bit_length())


def fused_supported(n: int, m: int, d: int, dtype) -> bool:
    """Whether clouds of ``n`` and ``m`` points in ``d`` dims of ``dtype`` fit the kernel."""
    return (
        _pl_triton is not None
        and _pad_points(n) <= MAX_POINTS
        and _pad_points(m) <= MAX_POINTS
        and 1 <= d <= 16384
        and jnp.dtype(dtype) in _SUPPORTED_DTYPES
    )


# --------------------------------------------------------------------------- kernel bodies


def _dot(a, b, *, trans_a=False, trans_b=False, precision):
    # what pl.dot did (removed in JAX 0.12): a 2-D product with float32 accumulation
    dims = (((0 if trans_a else 1,), (1 if trans_b else 0,)), ((), ()))
    return jax.lax.dot_general(a, b, dims, precision=precision, preferred_element_type=jnp.float32)


def _dot_precision(cfg: FusedConfig, dtype):
    if jnp.dtype(dtype) != jnp.float32:
        return None  # bf16 operands, float32 accumulation
    if cfg.interpret:
        return jax.lax.Precision.HIGHEST  # CPU: plain float32
    if cfg.dot_precision == "tf32x3":
        return jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3
    return jax.lax.Precision.HIGHEST


def _scaled_costs(x_ref, y_ref, *, scale, block_d, precision):
    """Cost tiles in bits, ``K = C * log2(e) / eps``: ``[n, m], [n, n], [m, m]``."""
    n, d = x_ref.shape
    m = y_ref.shape[0]
    f32 = jnp.float32

    def body(k, carry):
        kxy, kxx, kyy, nx, ny = carry
        sl = pl.ds(pl.multiple_of(k * block_d, block_d), block_d)
        xc, yc = x_ref[:, sl], y_ref[:, sl]
        kxy = kxy + _dot(xc, yc, trans_b=True, precision=precision)
        kxx = kxx + _dot(xc, xc, trans_b=True, precision=precision)
        kyy = kyy + _dot(yc, yc, trans_b=True, precision=precision)
        xf, yf = xc.astype(f32), yc.astype(f32)
        nx = nx + jnp.sum(xf * xf, axis=1)
        ny = ny + jnp.sum(yf * yf, axis=1)
        return kxy, kxx, kyy, nx, ny

    shapes = ((n, m), (n, n), (m, m), (n,), (m,))
    init = tuple(jnp.zeros(shape, f32) for shape in shapes)
    kxy, kxx, kyy, nx, ny = jax.lax.fori_loop(0, d // block_d, body, init)
    kxy = jnp.maximum(nx[:, None] + ny[None, :] - 2.0 * kxy, 0.0) * scale
    kxx = jnp.maximum(nx[:, None] + nx[None, :] - 2.0 * kxx, 0.0) * scale
    kyy = jnp.maximum(ny[:, None] + ny[None, :] - 2.0 * kyy, 0.0) * scale
    return kxy, kxx, kyy


def _log2_weights(w):
    return jnp.where(w > 0, jnp.log2(jnp.where(w > 0, w, 1.0)), _NEG)


def _neg_lse2(v, axis):
    """``-log2 sum_axis 2^v`` with a max shift."""
    mx = jnp.max(v, axis=axis)
    e = jnp.exp2(v - jnp.expand_dims(mx, axis))
    return -(mx + jnp.log2(jnp.sum(e, axis=axis)))


def _sym_update(p, t, lw):
    # Averaged symmetric update for weighted points; a zero-weight point takes the
    # plain c-transform (it influences nothing, and stays next to its fixed point).
    return jnp.where(lw > _NEG, 0.5 * (p + t), t)


def _log_sweep(kxy, kxx, kyy, la, lb, f, g, px, py):
    """One log-domain sweep of the three problems (potentials in bits)."""
    g = _neg_lse2(la[:, None] + f[:, None] - kxy, axis=0)
    f = _neg_lse2(lb[None, :] + g[None, :] - kxy, axis=1)
    px = _sym_update(px, _neg_lse2(la[None, :] + px[None, :] - kxx, axis=1), la)
    py = _sym_update(py, _neg_lse2(lb[None, :] + py[None, :] - kyy, axis=1), lb)
    return f, g, px, py


def _zero_potentials(n, m):
    z_n, z_m = jnp.zeros((n,), jnp.float32), jnp.zeros((m,), jnp.float32)
    return z_n, z_m, z_n, z_m


def _solve_log(kxy, kxx, kyy, a, b, num_iters):
    la, lb = _log2_weights(a), _log2_weights(b)

    def body(_, state):
        return _log_sweep(kxy, kxx, kyy, la, lb, *state)

    return jax.lax.fori_loop(0, num_iters, body, _zero_potentials(*kxy.shape))


def _gibbs(kxy, kxx, kyy, f, g, px, py):
    kt_xy = jnp.exp2(jnp.minimum(f[:, None] + g[None, :] - kxy, _MAX_EXPONENT))
    kt_xx = jnp.exp2(jnp.minimum(px[:, None] + px[None, :] - kxx, _MAX_EXPONENT))
    kt_yy = jnp.exp2(jnp.minimum(py[:, None] + py[None, :] - kyy, _MAX_EXPONENT))
    return kt_xy, kt_xx, kt_yy


def _scaling_sweep(kts, a, b, u, v, w, z):
    kt_xy, kt_xx, kt_yy = kts
    v = 1.0 / jnp.sum(kt_xy * (a * u)[:, None], axis=0)
    u = 1.0 / jnp.sum(kt_xy * (b * v)[None, :], axis=1)
    sw = 1.0 / jnp.sum(kt_xx * (a * w)[None, :], axis=1)
    sz = 1.0 / jnp.sum(kt_yy * (b * z)[None, :], axis=1)
    w = jnp.where(a > 0, jnp.sqrt(w * sw), sw)
    z = jnp.where(b > 0, jnp.sqrt(z * sz), sz)
    return u, v, w, z


def _solve_scaling(kxy, kxx, kyy, a, b, num_iters, absorb_every):
    la, lb = _log2_weights(a), _log2_weights(b)
    n, m = kxy.shape
    pots = _log_sweep(kxy, kxx, kyy, la, lb, *_zero_potentials(n, m))  # sweep 1, exact
    rest = num_iters - 1
    if rest == 0:
        return pots
    one_n, one_m = jnp.ones((n,), jnp.float32), jnp.ones((m,), jnp.float32)

    def sweeps(count, pots):
        kts = _gibbs(kxy, kxx, kyy, *pots)

        def body(_, s):
            return _scaling_sweep(kts, a, b, *s)

        u, v, w, z = jax.lax.fori_loop(0, count, body, (one_n, one_m, one_n, one_m))
        f, g, px, py = pots
        return f + jnp.log2(u), g + jnp.log2(v), px + jnp.log2(w), py + jnp.log2(z)

    full, last = divmod(rest, absorb_every)
    if last == 0:
        full, last = full - 1, absorb_every
    if full > 0:
        pots = jax.lax.fori_loop(0, full, lambda _, p: sweeps(absorb_every, p), pots)
    return sweeps(last, pots)


def _fwd_kernel(
    x_ref, y_ref, a_ref, b_ref, f_ref, g_ref, px_ref, py_ref, *, scale, num_iters, cfg, precision
):
    kxy, kxx, kyy = _scaled_costs(
        x_ref, y_ref, scale=scale, block_d=cfg.block_d, precision=precision
    )
    a, b = a_ref[...], b_ref[...]
    if cfg.variant == "log":
        f, g, px, py = _solve_log(kxy, kxx, kyy, a, b, num_iters)
    else:
        f, g, px, py = _solve_scaling(kxy, kxx, kyy, a, b, num_iters, cfg.absorb_every)
    f_ref[...], g_ref[...], px_ref[...], py_ref[...] = f, g, px, py


def _bwd_kernel(*refs, scale, cfg, precision):
    x_ref, y_ref, a_ref, b_ref, f_ref, g_ref, px_ref, py_ref, ct_ref, gx_ref, gy_ref = refs
    # precision: of the cost dots (input dtype); the gradient dots are float32.
    kxy, kxx, kyy = _scaled_costs(
        x_ref, y_ref, scale=scale, block_d=cfg.block_d, precision=precision
    )
    la, lb = _log2_weights(a_ref[...]), _log2_weights(b_ref[...])
    f, g, px, py = f_ref[...], g_ref[...], px_ref[...], py_ref[...]
    hf, hg = la + f, lb + g
    hx, hy = la + px, lb + py
    p_xy = jnp.exp2(hf[:, None] + hg[None, :] - kxy)  # plans, entries in [0, 1]
    p_xx = jnp.exp2(hx[:, None] + hx[None, :] - kxx)
    p_yy = jnp.exp2(hy[:, None] + hy[None, :] - kyy)
    coef = 2.0 * ct_ref[...]  # [1]
    rx = (jnp.sum(p_xy, axis=1) - jnp.sum(p_xx, axis=1))[:, None] * coef[None, :]
    ry = (jnp.sum(p_xy, axis=0) - jnp.sum(p_yy, axis=1))[:, None] * coef[None, :]
    p_xy, p_xx, p_yy = (p * coef[None, :] for p in (p_xy, p_xx, p_yy))
    d, block_d, f32 = x_ref.shape[1], cfg.block_d, jnp.float32
    # The gradient products are float32 x float32 whatever the input dtype.
    bprec = _dot_precision(cfg, jnp.float32)

    def body(k, carry):
        sl = pl.ds(pl.multiple_of(k * block_d, block_d), block_d)
        xc = x_ref[:, sl].astype(f32)
        yc = y_ref[:, sl].astype(f32)
        gx = xc * rx - _dot(p_xy, yc, precision=bprec) + _dot(p_xx, xc, precision=bprec)
        gy = (
            yc * ry
            - _dot(p_xy, xc, trans_a=True, precision=bprec)
            + _dot(p_yy, yc, precision=bprec)
        )
        gx_ref[:, sl] = gx.astype(gx_ref.dtype)
        gy_ref[:, sl] = gy.astype(gy_ref.dtype)
        return carry

    jax.lax.fori_loop(0, d // block_d, body, 0)


# --------------------------------------------------------------------------- pallas calls


def _compiler_params(cfg: FusedConfig, n: int, m: int):
    if cfg.interpret or _pl_triton is None:
        return None
    warps = cfg.num_warps
    if warps is None:
        tile = n * m + n * n + m * m
        tile *= 2 if cfg.variant == "scaling" else 1
        warps = 4 if tile <= 16384 else 8
    return _pl_triton.CompilerParams(num_warps=warps, num_stages=1)


def _pallas(kernel, name, x, y, vecs, outs, cfg, **static):
    """One program per pair: inputs x [B, n, d], y [B, m, d] and the [B, k] rows ``vecs``;
    ``outs``: the outputs' trailing shapes (a [B, k] row or a cloud) and dtypes."""
    bsz, n, d = x.shape
    m = y.shape[1]
    vec = lambda k: pl.BlockSpec((None, k), lambda i: (i, 0))
    cloud = lambda k: pl.BlockSpec((None, k, d), lambda i: (i, 0, 0))
    spec = lambda shape: cloud(shape[0]) if len(shape) == 2 else vec(shape[0])
    return pl.pallas_call(
        functools.partial(kernel, cfg=cfg, precision=_dot_precision(cfg, x.dtype), **static),
        out_shape=[jax.ShapeDtypeStruct((bsz, *shape), dt) for shape, dt in outs],
        grid=(bsz,),
        in_specs=[cloud(n), cloud(m), *(vec(v.shape[1]) for v in vecs)],
        out_specs=[spec(shape) for shape, _ in outs],
        compiler_params=_compiler_params(cfg, n, m),
        interpret=cfg.interpret,
        name=name,
    )(x, y, *vecs)


def _call_fwd(x, y, a, b, scale, num_iters, cfg):
    n, m, f32 = x.shape[1], y.shape[1], jnp.float32
    outs = [((n,), f32), ((m,), f32), ((n,), f32), ((m,), f32)]
    fwd = "sinkhorn_fused_fwd"
    return _pallas(_fwd_kernel, fwd, x, y, (a, b), outs, cfg, scale=scale, num_iters=num_iters)


def _call_bwd(x, y, a, b, pots, ct, scale, cfg):
    (n, d), m = x.shape[1:], y.shape[1]
    vecs = (a, b, *pots, ct[:, None].astype(jnp.float32))
    outs = [((n, d), x.dtype), ((m, d), y.dtype)]
    return _pallas(_bwd_kernel, "sinkhorn_fused_bwd", x, y, vecs, outs, cfg, scale=scale)


def _value(a, b, pots, scale):
    f, g, px, py = pots
    return (jnp.sum(a * (f - px), -1) + jnp.sum(b * (g - py), -1)) / scale


def _fused_core_fwd(x, y, a, b, scale, num_iters, cfg):
    pots = _call_fwd(x, y, a, b, scale, num_iters, cfg)
    return _value(a, b, pots, scale), (x, y, a, b, pots)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6))
def _fused_core(x, y, a, b, scale, num_iters, cfg):
    return _fused_core_fwd(x, y, a, b, scale, num_iters, cfg)[0]


def _fused_core_bwd(scale, num_iters, cfg, res, ct):
    del num_iters
    x, y, a, b, pots = res
    gx, gy = _call_bwd(x, y, a, b, pots, ct, scale, cfg)
    f, g, px, py = pots
    ga = ct[:, None] * (f - px) / scale
    gb = ct[:, None] * (g - py) / scale
    return gx, gy, ga.astype(a.dtype), gb.astype(b.dtype)


_fused_core.defvjp(_fused_core_fwd, _fused_core_bwd)


def _prepare(x, y, a, b, epsilon, num_iters, config):
    """Checked, flattened to B problems, padded (module docstring) -> (PreparedInputs,
    (x, y, a, b), scale = log2(e) / eps, num_iters, FusedConfig)."""
    cfg = FusedConfig() if config is None else config
    eps = check_epsilon(epsilon)
    iters = check_num_iters(num_iters)
    p = prepare_inputs(x, y, a, b)
    n, d = p.x.shape[-2:]
    m = p.y.shape[-2]
    if not fused_supported(n, m, d, p.x.dtype):
        raise ValueError(
            f"shape or dtype out of the fused kernel's range: n={n}, m={m} (padded to "
            f"{_pad_points(n)}, {_pad_points(m)}; at most {MAX_POINTS}), d={d}, dtype "
            f"{p.x.dtype} (float32 or bfloat16)"
        )
    bsz = math.prod(p.batch_shape)
    n_p, m_p = _pad_points(n), _pad_points(m)
    d_p = -(-d // cfg.block_d) * cfg.block_d
    xf = jnp.pad(p.x.reshape(bsz, n, d), ((0, 0), (0, n_p - n), (0, d_p - d)))
    yf = jnp.pad(p.y.reshape(bsz, m, d), ((0, 0), (0, m_p - m), (0, d_p - d)))
    af = jnp.pad(p.a.reshape(bsz, n).astype(jnp.float32), ((0, 0), (0, n_p - n)))
    bf = jnp.pad(p.b.reshape(bsz, m).astype(jnp.float32), ((0, 0), (0, m_p - m)))
    return p, (xf, yf, af, bf), LOG2E / eps, iters, cfg


def sinkhorn_divergence_fused(
    x, y, a=None, b=None, *, epsilon, num_iters, config: FusedConfig | None = None
):
    """Debiased Sinkhorn divergence through the fused Pallas kernels: arguments as
    :func:`recapa_jax.ot.sinkhorn.sinkhorn_divergence` (float32 or bfloat16, padded n, m
    <= 128; epsilon and num_iters static) -> ``[...]`` float32, differentiable w.r.t. x,
    y, a, b through the envelope-gradient custom VJP. ValueError outside the range."""
    p, arrays, scale, iters, cfg = _prepare(x, y, a, b, epsilon, num_iters, config)
    return _fused_core(*arrays, scale, iters, cfg).reshape(p.batch_shape)


def sinkhorn_potentials_fused(
    x, y, a=None, b=None, *, epsilon, num_iters, config: FusedConfig | None = None
):
    """Potentials ``(f, g, p_x, p_y)`` from the fused forward kernel (testing aid).

    Shapes ``[..., n], [..., m], [..., n], [..., m]``, in units of the cost (the
    kernel's base-2 potentials divided by ``log2(e) / eps``).
    """
    p, arrays, scale, iters, cfg = _prepare(x, y, a, b, epsilon, num_iters, config)
    pots = _call_fwd(*arrays, scale, iters, cfg)
    n, m = p.x.shape[-2], p.y.shape[-2]
    return tuple(
        (q[:, :k] / scale).reshape(*p.batch_shape, k)
        for q, k in zip(pots, (n, m, n, m), strict=True)
    )
