"""Throughput of the BabyAI adapter: bot demonstrations and the vectorised env.

``python -m benchmarks.babyai_throughput [--levels ...] [--demos 48] [--envs 64]
[--workers 2] [--vec-steps 60] [--json OUT]`` prints, per level:

- bot demonstrations in one process: episodes per second of wall time and per
  CPU-second (``time.process_time``: the figure for one idle core, whatever else
  runs on the machine), mean / max episode length, mean / max clauses, the longest
  prompt and clause in tokens;
- the same count with ``--workers`` spawned workers (wall, including their start);
- ``BabyAIVecEnv`` with ``--envs`` episodes on ``--workers`` workers driven by the
  bot's actions (ties analysis on, as for an agent): vector steps per second times N
  (env-steps/s) over ``--vec-steps`` steps and the workers' CPU seconds;
- once, the pure per-step overhead (pipes, pickling, stacking) of the vectorised env,
  measured by stepping episodes that have all ended.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time

import numpy as np

from recapa_jax.envs.babyai import vocab
from recapa_jax.envs.babyai.demos import demo_stats, episode_seeds, generate_demos
from recapa_jax.envs.babyai.vec_env import BabyAIVecEnv

DEFAULT_LEVELS = ("BabyAI-GoToSeq-v0", "BabyAI-SynthSeq-v0", "BabyAI-BossLevel-v0")


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def bench_demos(level_id: str, count: int, workers: int) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    d = generate_demos(level_id, count, seed=0, num_workers=0, cache_dir=None, progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats = demo_stats(d)
    t0 = time.perf_counter()
    generate_demos(level_id, count, seed=0, num_workers=workers, cache_dir=None, progress=False)
    wall_w = time.perf_counter() - t0
    lengths = np.asarray(d.episodes.lengths)
    return {
        **stats,
        "demos_per_s_1proc_wall": count / wall,
        "demos_per_cpu_s": count / cpu,
        "steps_per_cpu_s": float(lengths.sum()) / cpu,
        f"demos_per_s_{workers}workers_wall": count / wall_w,
    }


def bench_vec(level_id: str, n: int, workers: int, steps: int) -> dict:
    c0 = _children_cpu()
    t0 = time.perf_counter()
    venv = BabyAIVecEnv(level_id, episode_seeds(n, 1), num_workers=workers)
    start = time.perf_counter() - t0
    try:
        view = venv.reset()
        valid = 0
        t0 = time.perf_counter()
        for _ in range(steps):
            a = np.where(view["oracle_action"] >= 0, view["oracle_action"], 0).astype(np.int32)
            view, info = venv.step(a)
            valid += int(info["valid"].sum())
        wall = time.perf_counter() - t0
    finally:
        venv.close()
    cpu = _children_cpu() - c0
    return {
        "envs": n,
        "workers": workers,
        "start_s": start,
        "env_steps_per_s": n * steps / wall,
        "valid_env_steps_per_s": valid / wall,
        "worker_cpu_s": cpu,
        "valid_env_steps_per_worker_cpu_s": valid / max(cpu, 1e-9),
    }


def bench_overhead(n: int, workers: int, steps: int = 200) -> float:
    """ms per vector step spent outside the episodes (pipes, pickling, stacking): every
    episode has ended (``max_steps=1``), so stepping is a no-op in the workers."""
    with BabyAIVecEnv("BabyAI-GoToObj-v0", episode_seeds(n, 1), 1, num_workers=workers) as venv:
        venv.reset()
        venv.step(np.zeros(n, np.int32))
        t0 = time.perf_counter()
        for _ in range(steps):
            venv.step(np.zeros(n, np.int32))
        return 1e3 * (time.perf_counter() - t0) / steps


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--levels", nargs="+", default=list(DEFAULT_LEVELS))
    p.add_argument("--demos", type=int, default=48)
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--vec-steps", type=int, default=60)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.demos < 1 or args.envs < 1 or args.workers < 1 or args.vec_steps < 1:
        p.error("--demos, --envs, --workers and --vec-steps must be positive")
    out = {
        "cpus": os.cpu_count(),
        "load_avg_start": os.getloadavg(),
        "vocab_size": vocab.VOCAB_SIZE,
        "grammar_max_prompt_len": vocab.MAX_PROMPT_LEN,
        "grammar_max_subgoal_len": vocab.MAX_SUBGOAL_LEN,
        "grammar_max_subgoals": vocab.MAX_SUBGOALS,
        "levels": {},
    }
    for level_id in args.levels:
        demos = bench_demos(level_id, args.demos, args.workers)
        vec = bench_vec(level_id, args.envs, args.workers, args.vec_steps)
        out["levels"][level_id] = {"demos": demos, "vec_env": vec}
        print(
            f"{level_id}: demos {demos['demos_per_cpu_s']:.2f}/CPU-s "
            f"({demos['steps_per_cpu_s']:.0f} steps/CPU-s), "
            f"{demos['demos_per_s_1proc_wall']:.2f}/s wall in 1 process, "
            f"{demos[f'demos_per_s_{args.workers}workers_wall']:.2f}/s wall on {args.workers} "
            f"workers; length mean {demos['length_mean']:.1f} max {demos['length_max']}, "
            f"clauses mean {demos['subgoals_mean']:.2f} max {demos['subgoals_max']}, "
            f"prompt <= {demos['prompt_len_max']} tokens, clause <= {demos['subgoal_len_max']}, "
            f"O = {demos['obs_dim']}, bot failures {demos['bot_failed']}\n"
            f"    vec env N={vec['envs']} on {vec['workers']} workers: "
            f"{vec['env_steps_per_s']:.0f} env-steps/s ({vec['valid_env_steps_per_s']:.0f} "
            f"of running episodes), start {vec['start_s']:.1f} s, "
            f"worker CPU {vec['worker_cpu_s']:.1f} s "
            f"({vec['valid_env_steps_per_worker_cpu_s']:.0f} running-episode steps/CPU-s)",
            flush=True,
        )
    out["overhead_ms_per_vec_step"] = bench_overhead(args.envs, args.workers)
    print(
        f"per-step overhead (pipes, pickling, stacking) at N={args.envs} on {args.workers} "
        f"workers: {out['overhead_ms_per_vec_step']:.2f} ms per vector step"
    )
    out["load_avg_end"] = os.getloadavg()
    print(f"load average {out['load_avg_start']} -> {out['load_avg_end']} on {out['cpus']} CPUs")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
