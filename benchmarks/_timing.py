"""Shared benchmark helpers: device-synchronised timing, device description, JSON.

Used by every ``python -m benchmarks.<name>``:

* :func:`time_fn` - median wall time of a jitted function after warm-up, each call
  synchronised with :func:`jax.block_until_ready`, rotating over several input
  sets so that repeated calls do not just measure a warm cache.
* :func:`device_info` - platform, device kind, counts, JAX version and (on
  NVIDIA GPUs) ``nvidia-smi``'s name, max SM clock and memory.
* :func:`device_peaks` - the rates the benchmarks compare against: memory
  bandwidth measured here by a device-to-device copy, and arithmetic peaks from
  the datasheet of known GPUs (or a measured float32 matrix product elsewhere).
* :func:`write_json` - write a result dict (NumPy / JAX scalars converted).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "device_info",
    "device_peaks",
    "measure_bandwidth",
    "measure_matmul_flops",
    "time_fn",
    "write_json",
]

# Dense datasheet rates of GPUs this project is benchmarked on (FLOP/s).
# fp32: CUDA-core float32 FMA rate; tf32 / bf16: tensor-core dense rate.
_GPU_PEAKS = {
    "H100": {"fp32": 66.9e12, "tf32": 494.7e12, "bf16": 989.4e12},
    "H200": {"fp32": 66.9e12, "tf32": 494.7e12, "bf16": 989.4e12},
    "A100": {"fp32": 19.5e12, "tf32": 156e12, "bf16": 312e12},
}


def time_fn(
    fn: Callable,
    arg_sets: Sequence[tuple],
    *,
    warmup: int = 2,
    repeats: int = 10,
    min_time_s: float = 0.0,
) -> dict[str, Any]:
    """Time ``fn(*args)`` over rotating ``arg_sets``.

    Args:
      fn: a (jitted) function; its outputs are synchronised with
        ``jax.block_until_ready`` after every call.
      arg_sets: one or more argument tuples, used in turn.
      warmup: untimed calls first (the first one compiles).
      repeats: timed calls (at least); more are made while the total stays below
        ``min_time_s``.

    Returns:
      ``{"median_s", "min_s", "max_s", "repeats", "compile_s"}`` where
      ``compile_s`` is the duration of the first warm-up call.
    """
    if not arg_sets:
        raise ValueError("time_fn needs at least one argument set")
    compile_s = 0.0
    for i in range(max(1, warmup)):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*arg_sets[i % len(arg_sets)]))
        if i == 0:
            compile_s = time.perf_counter() - t0
    times: list[float] = []
    total = 0.0
    i = 0
    while len(times) < repeats or total < min_time_s:
        args = arg_sets[i % len(arg_sets)]
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        dt = time.perf_counter() - t0
        times.append(dt)
        total += dt
        i += 1
        if len(times) > 10_000:
            break
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "repeats": len(times),
        "compile_s": compile_s,
    }


def _nvidia_smi() -> dict[str, str]:
    try:
        out = subprocess.run(
            [
                "nvidia-smi",
                "--query-gpu=name,clocks.max.sm,clocks.sm,memory.total,driver_version",
                "--format=csv,noheader",
            ],
            capture_output=True,
            text=True,
            timeout=20,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {}
    first = out.splitlines()[0] if out else ""
    parts = [p.strip() for p in first.split(",")]
    keys = ["name", "max_sm_clock", "sm_clock", "memory_total", "driver"]
    return dict(zip(keys, parts, strict=False))


def device_info() -> dict[str, Any]:
    """Describe the default JAX device and the host."""
    dev = jax.devices()[0]
    info: dict[str, Any] = {
        "platform": dev.platform,
        "device_kind": getattr(dev, "device_kind", "unknown"),
        "device_count": jax.device_count(),
        "jax_version": jax.__version__,
        "host": platform.node(),
        "host_cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    cores = getattr(dev, "core_count", None)
    if cores:
        info["core_count"] = int(cores)
    if dev.platform == "gpu":
        info["nvidia_smi"] = _nvidia_smi()
    return info


def measure_bandwidth(nbytes: int = 1 << 30, repeats: int = 10) -> float:
    """Device memory bandwidth (bytes/s) of a copy-like kernel, counting read + write."""
    n = nbytes // 4
    x = jnp.arange(n, dtype=jnp.float32)
    f = jax.jit(lambda v: v * 1.000001 + 1.0)
    res = time_fn(f, [(x,)], warmup=2, repeats=repeats)
    return 2.0 * n * 4 / res["median_s"]


def measure_matmul_flops(size: int = 2048, dtype=jnp.float32, repeats: int = 5) -> float:
    """FLOP/s of a ``size^3`` matrix product at the highest precision."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(k1, (size, size), dtype)
    b = jax.random.normal(k2, (size, size), dtype)
    f = jax.jit(lambda u, v: jnp.matmul(u, v, precision=jax.lax.Precision.HIGHEST))
    res = time_fn(f, [(a, b)], warmup=1, repeats=repeats)
    return 2.0 * size**3 / res["median_s"]


def device_peaks(*, bandwidth_bytes: int | None = None) -> dict[str, Any]:
    """Rates to compare a benchmark against.

    Returns ``{"bandwidth_Bps", "fp32_flops", "mm_flops", "source"}``: the
    bandwidth is measured here; on a known GPU the float32 CUDA-core rate and the
    tensor-core TF32 rate come from the datasheet, elsewhere both are a measured
    float32 matrix product.
    """
    dev = jax.devices()[0]
    on_gpu = dev.platform == "gpu"
    nbytes = bandwidth_bytes or ((1 << 30) if on_gpu else (1 << 27))
    bw = measure_bandwidth(nbytes)
    kind = getattr(dev, "device_kind", "")
    table = next((v for k, v in _GPU_PEAKS.items() if k in kind), None)
    if on_gpu and table is not None:
        return {
            "bandwidth_Bps": bw,
            "fp32_flops": table["fp32"],
            "mm_flops": table["tf32"],
            "source": f"bandwidth: measured copy; FLOP/s: {kind} datasheet (fp32 CUDA core, "
            "tf32 tensor core, dense)",
        }
    mm = measure_matmul_flops(1024 if not on_gpu else 8192)
    return {
        "bandwidth_Bps": bw,
        "fp32_flops": mm,
        "mm_flops": mm,
        "source": "bandwidth: measured copy; FLOP/s: measured float32 matmul",
    }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray | jax.Array):
        return np.asarray(obj).tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON (NumPy / JAX values converted, non-finite -> null)."""
    dirname = os.path.dirname(os.fspath(path))
    if dirname:
        os.makedirs(dirname, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(_jsonable(obj), fh, indent=2)
        fh.write("\n")
