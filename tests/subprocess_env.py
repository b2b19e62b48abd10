"""Environment for tests that run JAX in a subprocess on forced CPU devices
(XLA_FLAGS must be set before JAX starts, so these tests cannot run in-process)."""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def forced_cpu_env(devices: int) -> dict:
    """``os.environ`` plus ``devices`` forced CPU devices, the repo on PYTHONPATH and the
    suite's persistent compilation cache."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["JAX_COMPILATION_CACHE_DIR"] = os.path.join(ROOT, ".cache", "jax")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env
