"""Environment steps/s of the ReCAPA evaluation rollout against the number of envs.

    python -m benchmarks.rollout_throughput --quick          # CPU: N in {8, 32}
    python -m benchmarks.rollout_throughput --envs 256,1024,4096 --steps 16

Variants, all in one run on one device, the same model and tasks: the plain
greedy policy (correction off), each tier alone, and all three tiers. Reports
env steps/s (N x steps / median wall time of one jitted rollout) and each
variant's time relative to the plain policy (the issue's budget: full
correction <= 2x the plain rollout at N = 4096 on a GPU). The model is freshly
initialised: throughput does not depend on the weights.

    python -m benchmarks.rollout_throughput --flops default,babyai [--envs 0]

``--flops PRESETS`` also reports the XLA-counted FLOPs of the policy's work per
episode-step (``act`` + ``observe`` vmapped over environments, the environment's own
step excluded) for each preset and variant; ``--envs 0`` skips the timing grid. XLA
counts a loop body once, so the trajectory tier's Sinkhorn iterations count once.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import jax
from tqdm.auto import tqdm

from benchmarks._timing import device_info, time_fn, write_json
from recapa_jax.inference.correction import TIER_SETTINGS as VARIANTS


def policy_step_flops(preset: str, variant: str, overrides=(), num_envs: int = 8) -> float:
    """XLA-counted FLOPs of one policy step (act + observe) per environment."""
    import jax.numpy as jnp

    from recapa_jax.config import build_config
    from recapa_jax.inference import make_policy, policy_params
    from recapa_jax.models import recapa as rm
    from recapa_jax.rollout import AgentView

    cfg = build_config(preset, list(overrides))
    mc = cfg.model
    cc = dataclasses.replace(cfg.correction, traced_tiers=False).tiers(variant)
    policy = make_policy(mc, cc)
    pp = policy_params(rm.init_params(jax.random.PRNGKey(0), mc), cc)
    n, s = num_envs, 3
    view = AgentView(
        obs=jnp.zeros((n, mc.obs_dim)),
        t=jnp.zeros(n, jnp.int32),
        prompt_tokens=jnp.ones((n, mc.max_text_len), jnp.int32),
        subgoal_tokens=jnp.ones((n, s, min(8, mc.max_text_len)), jnp.int32),
        num_subgoals=jnp.full(n, s, jnp.int32),
        marker_subgoal=jnp.zeros(n, jnp.int32),
    )
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    carry = jax.vmap(policy.init, (None, 0, 0))(pp, keys, view)

    def step(pp, carry, view, keys):
        action, carry, _ = jax.vmap(policy.act, (None, 0, 0, 0))(pp, carry, view, keys)
        return jax.vmap(policy.observe, (None, 0, 0, 0))(pp, carry, view, action)

    cost = jax.jit(step).lower(pp, carry, view, keys).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return float(cost["flops"]) / n


def flops_table(presets, variants, overrides=()) -> list[dict]:
    rows = [
        dict(preset=p, variant=v, mflop_per_episode_step=policy_step_flops(p, v, overrides) / 1e6)
        for p in presets
        for v in variants
    ]
    print(f"{'preset':>8} {'variant':>11} {'MFLOP/episode-step':>19}")
    for r in rows:
        print(f"{r['preset']:>8} {r['variant']:>11} {r['mflop_per_episode_step']:>19.3f}")
    return rows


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
    p.add_argument("--flops", default="", help="presets whose policy FLOPs to report")
    p.add_argument("--set", action="append", default=[], help="config override for --flops")
    p.add_argument("--json", default=os.path.join("results", "rollout_throughput.json"))
    args = p.parse_args(argv)
    envs_n = [int(x) for x in (args.envs or ("8,32" if args.quick else "256,1024,4096")).split(",")]
    envs_n = [n for n in envs_n if n != 0]
    steps = args.steps or (4 if args.quick else 16)
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad or any(n < 1 for n in envs_n) or steps < 1:
        raise SystemExit(f"error: bad --variants {bad} / --envs {envs_n} / --steps {steps}")
    flops = flops_table(args.flops.split(","), variants, args.set) if args.flops else []

    from recapa_jax import envs, rollout
    from recapa_jax.config import build_config
    from recapa_jax.inference import CorrectionConfig, make_policy, policy_params
    from recapa_jax.models import recapa as rm

    cfg = build_config("default", ["env.max_horizon=3"])
    env, mc = envs.HouseholdEnv(cfg.env), cfg.model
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
    if rows:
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
        {
            "device": device_info(),
            "rows": rows,
            "flops": flops,
            "overrides": args.set,
            "command": "benchmarks.rollout_throughput",
        },
    )
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
