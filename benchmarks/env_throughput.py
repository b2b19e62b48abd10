"""Throughput of the MJX household environment against the number of parallel envs.

    python -m benchmarks.env_throughput [--envs 64,256,1024] [--steps N]
        [--policy random|oracle|both] [--env household] [--repeats R]
        [--quick] [--json OUT.json]
    python -m benchmarks.env_throughput --demos PRESET [--json OUT.json]

For each batch size B: B environments under brax's training wrappers (vmap,
episode limit ``env.max_steps``, auto-reset, so every simulated step belongs to a
live episode), stepped ``--steps`` times inside one jitted ``lax.scan`` with
actions from a uniform random policy or from the oracle (the expert, whose
per-step cost includes its own state queries). Timing is device-synchronised
(``jax.block_until_ready``) after a warm-up call that compiles; the reported rate
is the median over ``--repeats`` timed calls, rotating over two initial batches.

Reported: environment steps/s (actions/s, summed over the batch), physics
steps/s (= environment steps/s x ``substeps``, the MJX steps run per action),
milliseconds per batched step, and the compile (first-call) time.

With ``--demos PRESET``: instead, the wall time of the preset's expert demonstrations
(its training and calibration sets, as the main job draws them, the demonstration
cache off) and the XLA compilations they ran (count and seconds).

Defaults: on a GPU B in 256 .. 16384; on the CPU (and with ``--quick``) B in
16, 64, 256 with fewer steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._timing import device_info, time_fn, write_json
from recapa_jax import envs
from recapa_jax.envs import oracle as oracle_lib

DEFAULT_JSON = "results/env_throughput.json"
DEMOS_JSON = "results/demos_throughput.json"
GPU_ENVS = (256, 1024, 4096, 16384)
CPU_ENVS = (16, 64, 256)


def make_stepper(env, num_envs: int, num_steps: int, policy: str):
    """Jitted ``(state, key) -> (state, episodes_done [])`` running ``num_steps`` batched steps.

    ``state`` is the wrapped batch state for ``num_envs`` environments.
    """
    from brax.envs.wrappers import training as brax_training

    wrapped = brax_training.wrap(env, episode_length=env.max_steps)

    def act(state, key):
        if policy == "random":
            return jax.random.randint(key, (num_envs,), 0, env.num_actions)
        return jax.vmap(lambda ws: oracle_lib.oracle(env.layout, ws)[0])(state.pipeline_state)

    def run(state, key):
        def body(carry, t):
            s, n_done = carry
            s = wrapped.step(s, act(s, jax.random.fold_in(key, t)))
            return (s, n_done + s.done.sum()), None

        (state, n_done), _ = jax.lax.scan(body, (state, jnp.float32(0.0)), jnp.arange(num_steps))
        return state, n_done

    reset = jax.jit(wrapped.reset)
    return reset, jax.jit(run), wrapped


def bench_one(env, num_envs: int, num_steps: int, policy: str, repeats: int) -> dict:
    reset, run, _ = make_stepper(env, num_envs, num_steps, policy)
    t0 = time.perf_counter()
    states = [
        jax.block_until_ready(reset(jax.random.split(jax.random.PRNGKey(s), num_envs)))
        for s in (0, 1)
    ]
    reset_s = time.perf_counter() - t0
    args = [(st, jax.random.PRNGKey(10 + i)) for i, st in enumerate(states)]
    res = time_fn(run, args, warmup=1, repeats=repeats)
    per_call = res["median_s"]
    env_sps = num_envs * num_steps / per_call
    _, n_done = run(*args[0])
    return {
        "policy": policy,
        "num_envs": num_envs,
        "steps_per_call": num_steps,
        "env_steps_per_s": env_sps,
        "physics_steps_per_s": env_sps * env.config.substeps,
        "ms_per_batched_step": 1e3 * per_call / num_steps,
        "median_call_s": per_call,
        "min_call_s": res["min_s"],
        "repeats": res["repeats"],
        "compile_s": res["compile_s"],
        "reset_compile_s": reset_s,
        "episodes_ended_per_call": float(n_done),
    }


def bench_demos(preset: str) -> dict:
    """Time ``suite.demonstrations`` + ``suite.calibration_demonstrations`` of a preset."""
    import os

    from recapa_jax import config, suites

    os.environ["RECAPA_DEMO_CACHE"] = "off"
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda ev, secs, **kw: (
            compiles.append(secs) if ev.endswith("backend_compile_duration") else None
        )
    )
    cfg = config.preset(preset)
    suite = suites.get(cfg.suite)
    cfg = suite.resolve(cfg)
    t0 = time.perf_counter()
    eps = suite.demonstrations(cfg, progress=False)
    t1 = time.perf_counter()
    cal = suite.calibration_demonstrations(cfg, progress=False) if cfg.data.calibration else None
    t2 = time.perf_counter()
    n = int(eps.lengths.shape[0]) + (0 if cal is None else int(cal.lengths.shape[0]))
    return {
        "preset": preset,
        "episodes": n,
        "demos_s": t1 - t0,
        "calibration_s": t2 - t1,
        "episodes_per_s": n / (t2 - t0),
        "compiles": len(compiles),
        "compile_s": sum(compiles),
        "success": float(np.mean(eps.success)),
        "mean_length": float(np.mean(eps.lengths)),
    }


def _parse_envs(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(
            f"--envs must be a comma list of ints, got {text!r}"
        ) from e
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"--envs needs positive counts, got {text!r}")
    return vals


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.env_throughput", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--envs", type=_parse_envs, default=None, help="comma list of batch sizes")
    p.add_argument("--steps", type=int, default=None, help="batched steps per timed call")
    p.add_argument("--policy", default="random", choices=("random", "oracle", "both"))
    p.add_argument(
        "--env", default="household", help=f"registered env ({', '.join(envs.REGISTRY)})"
    )
    p.add_argument("--repeats", type=int, default=None, help="timed calls per size (median)")
    p.add_argument(
        "--quick", action="store_true", help="CPU-sized: 16,64,256 envs, 8 steps, 3 repeats"
    )
    p.add_argument(
        "--json", default=DEFAULT_JSON, help=f"output JSON (default {DEFAULT_JSON}; '' for none)"
    )
    p.add_argument("--demos", metavar="PRESET", help="time a preset's demonstrations instead")
    args = p.parse_args(argv)
    if args.demos:
        r = bench_demos(args.demos)
        print(
            f"{r['preset']} demonstrations: {r['episodes']} episodes in "
            f"{r['demos_s'] + r['calibration_s']:.1f} s ({r['episodes_per_s']:.2f} episodes/s; "
            f"training set {r['demos_s']:.1f} s, calibration {r['calibration_s']:.1f} s), "
            f"{r['compiles']} compilations ({r['compile_s']:.1f} s), oracle success "
            f"{r['success']:.3f}, mean length {r['mean_length']:.2f}"
        )
        if args.json:
            path = DEMOS_JSON if args.json == DEFAULT_JSON else args.json
            write_json(path, {"benchmark": "demos", "device": device_info(), **r})
            print(f"wrote {path}")
        return 0

    on_gpu = jax.devices()[0].platform == "gpu"
    if args.quick:
        sizes, steps, repeats = list(CPU_ENVS), 8, 3
    elif on_gpu:
        sizes, steps, repeats = list(GPU_ENVS), 64, 5
    else:
        sizes, steps, repeats = list(CPU_ENVS), 16, 3
    sizes = args.envs or sizes
    steps = args.steps or steps
    repeats = args.repeats or repeats
    if steps < 1 or repeats < 1:
        p.error(f"need --steps >= 1 and --repeats >= 1, got {steps} and {repeats}")
    try:
        env = envs.make(args.env)
    except ValueError as e:
        p.error(str(e))
    policies = ("random", "oracle") if args.policy == "both" else (args.policy,)

    info = device_info()
    cfg = env.config
    print(
        f"household env throughput on {info['platform']} ({info['device_kind']}, "
        f"{info['device_count']} device(s), jax {info['jax_version']}): env {args.env!r}, "
        f"{cfg.substeps} physics substeps of {cfg.timestep * 1e3:g} ms per action, "
        f"{cfg.num_objects} objects, {steps} steps per call, median of {repeats}"
    )
    hdr = (
        f"{'policy':<7} {'envs':>6} {'env steps/s':>12} {'physics steps/s':>16} "
        f"{'ms/step':>9} {'compile s':>10}"
    )
    print(hdr)
    print("-" * len(hdr))
    rows = []
    for pol in policies:
        for n in sizes:
            r = bench_one(env, n, steps, pol, repeats)
            rows.append(r)
            print(
                f"{pol:<7} {n:>6} {r['env_steps_per_s']:>12,.0f} "
                f"{r['physics_steps_per_s']:>16,.0f} "
                f"{r['ms_per_batched_step']:>9.2f} {r['compile_s']:>10.1f}",
                flush=True,
            )
    out = {
        "benchmark": "env_throughput",
        "config": {
            "env": args.env,
            "env_config": dataclasses.asdict(cfg),
            "steps_per_call": steps,
            "repeats": repeats,
            "policies": list(policies),
            "envs": sizes,
        },
        "device": info,
        "results": rows,
    }
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
