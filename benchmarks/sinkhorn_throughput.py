"""Sinkhorn-divergence throughput: OTT-JAX vs a plain JAX loop vs the project's fast path.

    python -m benchmarks.sinkhorn_throughput [--quick | --headline | --grid full]
        [--json OUT.json] [--plot OUT.png] [--impls ott_default,ott_fixed,reference,fast]
        [--B 32,4096] [--n 64] [--m 16] [--d 256] [--iters 50] [--eps 0.05]
        [--dtypes float32,bfloat16] [--modes fwd,fwd_bwd] [--repeats 10]

Implementations, side by side on one device in one run:

* ``ott_default``: OTT-JAX ``sinkhorn_divergence`` with its defaults (threshold
  1e-3 stopping, a while-loop under vmap), at the same epsilon;
* ``ott_fixed``: OTT-JAX with ``min_iterations == max_iterations == iters``;
* ``reference``: the straightforward log-domain JAX implementation (autodiff
  through the unrolled iterations for the backward pass);
* ``fast``: ``recapa_jax.ot.sinkhorn.sinkhorn_divergence`` with
  ``impl="auto"`` (the fused Pallas kernel on a GPU in range, OTT otherwise; the
  ``path`` column says which ran);
* ``fused_log``, ``fused_scaling``: the fused kernel forced to a variant (GPU).

For each point: median time over repeats after warm-up (device-synchronised,
rotating two input sets), divergences per second, achieved bytes/s and FLOP/s
against the device floor, and the max relative deviation of the divergences
from a float64 NumPy reference computed on the first pairs, both for the same
algorithm and iteration count (``err_same``) and for a converged solve
(``err_conv``: what the fixed count costs in accuracy).

The floor (stated in the output): the fewest bytes that must move - read x and
y once, write the divergences, and for forward + backward also write the two
gradients - over the measured copy bandwidth; and the fewest FLOPs - the three
cost matrices ``2 d (nm + n^2 + m^2)``, the Sinkhorn sweeps as matrix-vector
products ``2 iters (2nm + n^2 + m^2)``, and for the backward the plan-times-points
products ``2 d (2nm + n^2 + m^2)`` - with the matrix products at the tensor-core
rate and the sweeps at the float32 CUDA-core rate. ``floor = max(bytes / BW,
FLOP time)``; ``x_floor = time / floor``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
import sys
import time
import traceback
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._timing import device_info, device_peaks, time_fn, write_json
from recapa_jax.ot.fused import FusedConfig, fused_supported
from recapa_jax.ot.reference import sinkhorn_divergence_reference
from recapa_jax.ot.sinkhorn import (
    resolve_impl,
    sinkhorn_divergence,
    sinkhorn_divergence_ott,
)

ALL_IMPLS = ("ott_default", "ott_fixed", "reference", "fast", "fused_log", "fused_scaling")
DEFAULT_IMPLS = ("ott_default", "ott_fixed", "reference", "fast")
HEADLINE = {"B": 4096, "n": 64, "m": 16, "d": 256, "iters": 50, "eps": 0.05}


@dataclasses.dataclass(frozen=True)
class Point:
    B: int
    n: int
    m: int
    d: int
    iters: int
    eps: float
    dtype: str
    mode: str  # "fwd" | "fwd_bwd"


# --------------------------------------------------------------------------- inputs / reference


def make_inputs(key, B, n, m, d, dtype):
    """Unit-norm clouds ``x [B, n, d]``, ``y [B, m, d]`` from two different laws."""
    k1, k2, k3 = jax.random.split(key, 3)
    x = jax.random.normal(k1, (B, n, d), jnp.float32)
    shift = jax.random.normal(k3, (B, 1, d), jnp.float32)
    shift = 1.5 * shift / jnp.linalg.norm(shift, axis=-1, keepdims=True)
    y = jax.random.normal(k2, (B, m, d), jnp.float32) / math.sqrt(d) + shift
    x = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    y = y / jnp.linalg.norm(y, axis=-1, keepdims=True)
    return x.astype(dtype), y.astype(dtype)


def _np_lse(v, axis):
    mx = np.max(v, axis=axis, keepdims=True)
    return np.squeeze(mx, axis) + np.log(np.sum(np.exp(v - mx), axis=axis))


def reference_f64(x, y, eps, iters):
    """Float64 NumPy divergences ``[B]`` of ``x [B, n, d]``, ``y [B, m, d]`` (uniform weights).

    Same iterates as the project's implementations (alternating (x, y) updates,
    averaged symmetric updates, see ``sinkhorn_reference``).
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    n, m = x.shape[1], y.shape[1]

    def cost(u, v):
        sq = (u * u).sum(-1)[:, :, None] + (v * v).sum(-1)[:, None, :]
        return np.maximum(sq - 2 * u @ v.transpose(0, 2, 1), 0.0)

    cxy, cxx, cyy = cost(x, y), cost(x, x), cost(y, y)
    la, lb = -math.log(n), -math.log(m)
    f = np.zeros(x.shape[:2])
    px = np.zeros(x.shape[:2])
    g = np.zeros(y.shape[:2])
    py = np.zeros(y.shape[:2])
    for _ in range(iters):
        g = -eps * _np_lse(la + (f[:, :, None] - cxy) / eps, axis=1)
        f = -eps * _np_lse(lb + (g[:, None, :] - cxy) / eps, axis=2)
        px = 0.5 * (px - eps * _np_lse(la + (px[:, None, :] - cxx) / eps, axis=2))
        py = 0.5 * (py - eps * _np_lse(lb + (py[:, None, :] - cyy) / eps, axis=2))
    return (f - px).mean(-1) + (g - py).mean(-1)


# --------------------------------------------------------------------------- implementations


def _impl_fn(name: str, eps: float, iters: int, fused_cfg: FusedConfig):
    if name == "ott_default":
        return lambda x, y: sinkhorn_divergence_ott(x, y, epsilon=eps, num_iters=None)
    if name == "ott_fixed":
        return lambda x, y: sinkhorn_divergence_ott(x, y, epsilon=eps, num_iters=iters)
    if name == "reference":
        return lambda x, y: sinkhorn_divergence_reference(x, y, epsilon=eps, num_iters=iters)
    if name == "fast":
        return lambda x, y: sinkhorn_divergence(
            x, y, epsilon=eps, num_iters=iters, impl="auto", fused_config=fused_cfg
        )
    if name in ("fused_log", "fused_scaling"):
        cfg = dataclasses.replace(fused_cfg, variant=name.split("_")[1])
        return lambda x, y: sinkhorn_divergence(
            x, y, epsilon=eps, num_iters=iters, impl="fused", fused_config=cfg
        )
    raise ValueError(f"unknown implementation {name!r}; choose from {ALL_IMPLS}")


def _path(name: str, p: Point) -> str:
    if name == "fast":
        return resolve_impl("auto", p.n, p.m, p.d, jnp.dtype(p.dtype))
    return {"ott_default": "ott", "ott_fixed": "ott"}.get(name, name)


def _compiled(name, p: Point, fused_cfg):
    fn = _impl_fn(name, p.eps, p.iters, fused_cfg)
    if p.mode == "fwd":
        return jax.jit(fn)

    def fwd_bwd(x, y):
        vals, vjp = jax.vjp(fn, x, y)
        return vals, vjp(jnp.ones_like(vals))

    return jax.jit(fwd_bwd)


# --------------------------------------------------------------------------- floor


def floor_counts(p: Point) -> dict[str, float]:
    """Fewest bytes and FLOPs of one grid point (see the module docstring)."""
    item = jnp.dtype(p.dtype).itemsize
    inputs = p.B * (p.n + p.m) * p.d * item
    nbytes = inputs + 4 * p.B
    cost_mm = 2.0 * p.d * (p.n * p.m + p.n**2 + p.m**2) * p.B
    sweeps = 2.0 * p.iters * (2 * p.n * p.m + p.n**2 + p.m**2) * p.B
    mm = cost_mm
    if p.mode == "fwd_bwd":
        nbytes += inputs  # the gradients
        mm += 2.0 * p.d * (2 * p.n * p.m + p.n**2 + p.m**2) * p.B
    return {"bytes": float(nbytes), "mm_flops": mm, "vec_flops": sweeps, "flops": mm + sweeps}


def floor_time(counts: dict[str, float], peaks: dict[str, Any]) -> dict[str, float]:
    t_mem = counts["bytes"] / peaks["bandwidth_Bps"]
    t_flop = counts["mm_flops"] / peaks["mm_flops"] + counts["vec_flops"] / peaks["fp32_flops"]
    return {"t_mem_s": t_mem, "t_flop_s": t_flop, "floor_s": max(t_mem, t_flop)}


# --------------------------------------------------------------------------- grid


def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v]


def _floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",") if v]


def _strs(s: str) -> list[str]:
    return [v for v in s.split(",") if v]


def build_grid(args) -> list[Point]:
    """Grid points from the preset (``--quick``, ``--headline``, ``--grid``) and overrides."""
    if args.quick:
        base = dict(
            B=[32, 128], n=[32], m=[8], d=[64], iters=[20], eps=[0.05],
            dtypes=["float32"], modes=["fwd", "fwd_bwd"],
        )  # fmt: skip
    elif args.headline:
        h = HEADLINE
        base = dict(
            B=[h["B"]], n=[h["n"]], m=[h["m"]], d=[h["d"]], iters=[h["iters"]], eps=[h["eps"]],
            dtypes=["float32"], modes=["fwd_bwd", "fwd"],
        )  # fmt: skip
    elif args.grid == "full":
        base = dict(
            B=[32, 256, 1024, 4096, 16384], n=[16, 64, 256], m=[8, 16, 64], d=[64, 256, 768],
            iters=[20, 50], eps=[0.05, 0.1], dtypes=["float32", "bfloat16"],
            modes=["fwd", "fwd_bwd"],
        )  # fmt: skip
    else:  # "default": throughput-vs-B at the headline shape
        base = dict(
            B=[32, 256, 1024, 4096, 16384], n=[64], m=[16], d=[256], iters=[50], eps=[0.05],
            dtypes=["float32"], modes=["fwd_bwd", "fwd"],
        )  # fmt: skip
    for key, parse in (("B", _ints), ("n", _ints), ("m", _ints), ("d", _ints), ("iters", _ints),
                       ("eps", _floats), ("dtypes", _strs), ("modes", _strs)):  # fmt: skip
        val = getattr(args, key)
        if val:
            base[key] = parse(val)
    for mode in base["modes"]:
        if mode not in ("fwd", "fwd_bwd"):
            raise ValueError(f"--modes entries must be fwd or fwd_bwd, got {mode!r}")
    for dt in base["dtypes"]:
        if dt not in ("float32", "bfloat16"):
            raise ValueError(f"--dtypes entries must be float32 or bfloat16, got {dt!r}")
    pts = [
        Point(B, n, m, d, it, eps, dt, mode)
        for mode, dt, n, m, d, it, eps, B in itertools.product(
            base["modes"], base["dtypes"], base["n"], base["m"], base["d"], base["iters"],
            base["eps"], base["B"],
        )
    ]  # fmt: skip
    return pts


# --------------------------------------------------------------------------- run


def run_point(p: Point, impls, peaks, fused_cfg, repeats, n_check, log) -> list[dict[str, Any]]:
    keys = jax.random.split(jax.random.PRNGKey(p.B * 7919 + p.n * 31 + p.m + p.d), 2)
    dtype = jnp.dtype(p.dtype)
    arg_sets = [make_inputs(k, p.B, p.n, p.m, p.d, dtype) for k in keys]
    x0, y0 = arg_sets[0]
    nc = min(n_check, p.B)
    xs = np.asarray(x0[:nc].astype(jnp.float32))
    ys = np.asarray(y0[:nc].astype(jnp.float32))
    ref_same = reference_f64(xs, ys, p.eps, p.iters)
    ref_conv = reference_f64(xs, ys, p.eps, max(1000, 10 * p.iters))
    counts = floor_counts(p)
    fl = floor_time(counts, peaks)
    rows = []
    for name in impls:
        row: dict[str, Any] = {**dataclasses.asdict(p), "impl": name, "path": _path(name, p)}
        row.update(counts)
        row.update(fl)
        if name in ("fused_log", "fused_scaling") and not fused_supported(p.n, p.m, p.d, dtype):
            row["error"] = "out of the fused kernel's range"
            rows.append(row)
            continue
        if name in ("fused_log", "fused_scaling") and jax.default_backend() == "cpu":
            row["error"] = "skipped on CPU (interpret mode)"
            rows.append(row)
            continue
        try:
            fn = _compiled(name, p, fused_cfg)
            out = fn(x0, y0)
            vals = out if p.mode == "fwd" else out[0]
            div = np.asarray(vals[:nc], np.float64)
            if p.mode == "fwd_bwd":
                row["grad_finite"] = bool(
                    all(bool(jnp.all(jnp.isfinite(g.astype(jnp.float32)))) for g in out[1])
                )
            row["err_same"] = float(np.max(np.abs(div - ref_same) / np.abs(ref_same)))
            row["err_conv"] = float(np.max(np.abs(div - ref_conv) / np.abs(ref_conv)))
            t = time_fn(fn, arg_sets, warmup=2, repeats=repeats)
            row.update(t)
            ts = t["median_s"]
            row["divs_per_s"] = p.B / ts
            row["achieved_Bps"] = counts["bytes"] / ts
            row["achieved_flops"] = counts["flops"] / ts
            row["x_floor"] = ts / fl["floor_s"]
        except Exception as err:  # noqa: BLE001 - record and go on with the grid
            row["error"] = f"{type(err).__name__}: {str(err).splitlines()[0][:300]}"
            log(traceback.format_exc(limit=3))
        rows.append(row)
    base = next((r for r in rows if r["impl"] == "ott_fixed" and "median_s" in r), None)
    for r in rows:
        if base is not None and "median_s" in r:
            r["speedup_vs_ott_fixed"] = base["median_s"] / r["median_s"]
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    hdr = (
        f"{'mode':8} {'B':>6} {'n':>4} {'m':>3} {'d':>4} {'dtype':8} {'it':>3} {'eps':>5} "
        f"{'impl':13} {'path':9} {'ms':>9} {'div/s':>10} {'GB/s':>7} {'GFLOP/s':>8} "
        f"{'floor ms':>8} {'x_floor':>7} {'vs ott_fx':>9} {'err_same':>8} {'err_conv':>8}"
    )
    lines = [hdr, "-" * len(hdr)]
    for r in rows:
        head = (
            f"{r['mode']:8} {r['B']:>6} {r['n']:>4} {r['m']:>3} {r['d']:>4} {r['dtype']:8} "
            f"{r['iters']:>3} {r['eps']:>5} {r['impl']:13} {r['path']:9} "
        )
        if "median_s" not in r:
            lines.append(head + f"ERROR {r.get('error', '?')}")
            continue
        sp = r.get("speedup_vs_ott_fixed")
        lines.append(
            head
            + f"{r['median_s'] * 1e3:>9.3f} {r['divs_per_s']:>10.3g} "
            + f"{r['achieved_Bps'] / 1e9:>7.1f} {r['achieved_flops'] / 1e9:>8.0f} "
            + f"{r['floor_s'] * 1e3:>8.3f} {r['x_floor']:>7.2f} "
            + (f"{sp:>9.2f} " if sp is not None else f"{'-':>9} ")
            + f"{r['err_same']:>8.1e} {r['err_conv']:>8.1e}"
        )
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: str) -> None:
    """Throughput (divergences/s) vs B, one panel per (mode, shape, dtype) group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        if "median_s" in r:
            key = (r["mode"], r["n"], r["m"], r["d"], r["dtype"], r["iters"], r["eps"])
            groups.setdefault(key, []).append(r)
    groups = {k: v for k, v in groups.items() if len({r["B"] for r in v}) >= 1}
    if not groups:
        return
    keys = sorted(groups)
    cols = min(2, len(keys))
    nrows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(6 * cols, 4 * nrows), squeeze=False)
    for ax, key in zip(axes.flat, keys, strict=False):
        for impl in sorted({r["impl"] for r in groups[key]}):
            pts = sorted((r["B"], r["divs_per_s"]) for r in groups[key] if r["impl"] == impl)
            ax.plot([b for b, _ in pts], [v for _, v in pts], marker="o", label=impl)
        mode, n, m, d, dt, it, eps = key
        ax.set_title(f"{mode}: n={n} m={m} d={d} {dt} iters={it} eps={eps}", fontsize=9)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("batch B (pairs)")
        ax.set_ylabel("divergences / s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.tight_layout()
    dirname = os.path.dirname(path)
    if dirname:
        os.makedirs(dirname, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.sinkhorn_throughput", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--quick", action="store_true", help="small CPU subset (~1-2 min)")
    ap.add_argument("--headline", action="store_true", help="only the headline point")
    ap.add_argument("--grid", choices=("default", "full"), default="default")
    ap.add_argument("--impls", default=",".join(DEFAULT_IMPLS), help=f"subset of {ALL_IMPLS}")
    for name in ("B", "n", "m", "d", "iters", "eps", "dtypes", "modes"):
        ap.add_argument(f"--{name}", default="", help="comma-separated override")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--n-check", type=int, default=8, help="pairs checked against float64")
    ap.add_argument("--json", default="", help="write results here")
    ap.add_argument("--plot", default="", help="write the throughput-vs-B plot here")
    ap.add_argument("--variant", default="scaling", choices=("scaling", "log"))
    ap.add_argument("--absorb-every", type=int, default=FusedConfig.absorb_every)
    ap.add_argument("--block-d", type=int, default=FusedConfig.block_d)
    ap.add_argument("--num-warps", type=int, default=0, help="0: heuristic")
    ap.add_argument("--dot-precision", default="tf32x3", choices=("tf32x3", "ieee"))
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    impls = _strs(args.impls)
    for name in impls:
        if name not in ALL_IMPLS:
            ap.error(f"unknown implementation {name!r}; choose from {ALL_IMPLS}")
    fused_cfg = FusedConfig(
        variant=args.variant,
        absorb_every=args.absorb_every,
        block_d=args.block_d,
        num_warps=args.num_warps or None,
        dot_precision=args.dot_precision,
    )
    points = build_grid(args)
    log = (lambda s: print(s, file=sys.stderr)) if args.verbose else (lambda s: None)

    from tqdm import tqdm

    info = device_info()
    peaks = device_peaks()
    cmd = "python -m benchmarks.sinkhorn_throughput " + " ".join(argv or sys.argv[1:])
    result: dict[str, Any] = {
        "command": cmd.strip(),
        "device": info,
        "peaks": peaks,
        "fused_config": dataclasses.asdict(fused_cfg),
        "floor_definition": (
            "floor = max(bytes/bandwidth, mm_flops/mm_peak + vec_flops/fp32_peak); bytes = "
            "read x, y once + write divergences (+ write grad x, grad y for fwd_bwd); mm_flops "
            "= 2d(nm+n^2+m^2) cost matrices (+ 2d(2nm+n^2+m^2) gradient products); vec_flops "
            "= 2 iters (2nm+n^2+m^2) matrix-vector sweeps"
        ),
        "rows": [],
    }
    t0 = time.time()
    for p in tqdm(points, desc="sinkhorn grid", unit="pt", file=sys.stderr):
        rows = run_point(p, impls, peaks, fused_cfg, args.repeats, args.n_check, log)
        result["rows"].extend(rows)
        result["elapsed_s"] = time.time() - t0
        if args.json:
            write_json(args.json, result)
    kind = info.get("device_kind", "?")
    smi = info.get("nvidia_smi", {})
    print(f"device: {info['platform']} {kind} {smi.get('name', '')} (jax {info['jax_version']})")
    print(
        f"peaks: bandwidth {peaks['bandwidth_Bps'] / 1e9:.0f} GB/s, fp32 "
        f"{peaks['fp32_flops'] / 1e9:.0f} GFLOP/s, matmul {peaks['mm_flops'] / 1e9:.0f} "
        f"GFLOP/s ({peaks['source']})"
    )
    print(f"floor: {result['floor_definition']}")
    print(format_table(result["rows"]))
    if args.json:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    if args.plot:
        plot(result["rows"], args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
