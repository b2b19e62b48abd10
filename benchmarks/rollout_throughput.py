"""Environment steps/s of the ReCAPA evaluation rollout against the number of envs.

    python -m benchmarks.rollout_throughput --quick          # CPU: N in {8, 32}
    python -m benchmarks.rollout_throughput --envs 256,1024,4096 --steps 16

Variants, all in one run on one device, the same model and tasks: the plain
greedy policy (correction off), each tier alone, and all three tiers. Reports
env steps/s (N x steps / median wall time of one jitted rollout) and each
variant's time relative to the plain policy (the issue's budget: full
correction <= 2x the plain rollout at N = 4096 on a GPU). The model is freshly
initialised: throughput does not depend on the weights.
"""

from __future__ import annotations

import argparse
import os

import jax
from tqdm.auto import tqdm

from benchmarks._timing import device_info, time_fn, write_json
from recapa_jax.inference.correction import TIER_SETTINGS as VARIANTS


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.rollout_throughput", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--envs", default=None, help="comma-separated N (default 256,1024,4096; --quick 8,32)"
    )
    p.add_argument("--steps", type=int, default=None, help="rollout length (default 16; --quick 4)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"subset of {list(VARIANTS)}")
    p.add_argument("--quick", action="store_true", help="small CPU configuration")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default=os.path.join("results", "rollout_throughput.json"))
    args = p.parse_args(argv)
    envs_n = [int(x) for x in (args.envs or ("8,32" if args.quick else "256,1024,4096")).split(",")]
    steps = args.steps or (4 if args.quick else 16)
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad or any(n < 1 for n in envs_n) or steps < 1:
        raise SystemExit(f"error: bad --variants {bad} / --envs {envs_n} / --steps {steps}")

    from recapa_jax import envs, rollout
    from recapa_jax.config import build_config
    from recapa_jax.inference import CorrectionConfig, make_policy, policy_params
    from recapa_jax.models import recapa as rm

    env = envs.make("household", max_horizon=3)
    mc = build_config("default", ["env.max_horizon=3"]).model
    params = rm.init_params(jax.random.PRNGKey(0), mc)
    rows = []
    grid = [(n, v) for n in envs_n for v in variants]
    for n, v in tqdm(grid, desc="rollout grid"):
        cc = CorrectionConfig(traced_tiers=False).tiers(v)  # time each tier alone
        runner = rollout.make_runner(env, make_policy(mc, cc), steps)
        keys = [jax.random.split(jax.random.PRNGKey(s), n) for s in range(2)]
        pp = policy_params(params, cc)
        t = time_fn(runner, [(k, pp) for k in keys], warmup=1, repeats=args.repeats)
        rows.append(
            dict(
                envs=n,
                variant=v,
                steps=steps,
                median_s=t["median_s"],
                compile_s=t["compile_s"],
                env_steps_per_s=n * steps / t["median_s"],
            )
        )
    base = {r["envs"]: r["median_s"] for r in rows if r["variant"] == "off"}
    print(f"{'N':>6} {'variant':>11} {'env steps/s':>12} {'time/off':>9} {'compile s':>9}")
    for r in rows:
        r["time_vs_off"] = r["median_s"] / base[r["envs"]] if r["envs"] in base else None
        rel = f"{r['time_vs_off']:.2f}x" if r["time_vs_off"] else "-"
        print(
            f"{r['envs']:>6} {r['variant']:>11} {r['env_steps_per_s']:>12.1f} {rel:>9} "
            f"{r['compile_s']:>9.1f}"
        )
    write_json(
        args.json,
        {"device": device_info(), "rows": rows, "command": "benchmarks.rollout_throughput"},
    )
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
