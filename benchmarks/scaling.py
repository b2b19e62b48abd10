"""Multi-device scaling of the ReCAPA train step and evaluation rollout.

    python -m benchmarks.scaling --quick                 # CPU: 1, 2 devices, tiny sizes
    python -m benchmarks.scaling --devices 1,2,4,8 [--per-device-batch 32]
        [--per-device-envs 512] [--global-batch B] [--global-envs N] [--variant all]

For each device count k in ``--devices`` (those <= ``jax.device_count()``; 1 is always
measured, it is the baseline), on a 1-D ``data`` mesh over the first k devices:

* train: the data-parallel train step (``make_train_step`` + ``make_sample_fn`` as in
  ``benchmarks.train_step``: synthetic episodes, state replicated, batch split over the
  mesh), timing the training loop's unit of work, on-device batch sampling + one step.
  Reported as steps/s and samples/s.
* rollout: env steps/s (N x steps / wall time) of the jitted evaluation rollout with
  the env axis split over the mesh (``rollout.make_runner(..., mesh=mesh)``), the
  ``household`` env, a freshly initialised model (throughput does not depend on the
  weights) and ``inference.make_policy`` with the ``--variant`` correction tiers
  (default ``all``, as the main job evaluates).

Both under weak scaling (fixed per-device size: global = k x ``--per-device-batch`` /
``--per-device-envs``) and strong scaling (fixed global size: ``--global-batch`` /
``--global-envs``, default per-device x the largest k). Efficiency against 1 device:
weak ``thr_k / (k * thr_1)``; strong ``speedup / k = (thr_k / thr_1) / k`` (the work is
fixed, so the speed-up is the throughput ratio), thr being samples/s or env steps/s.
Points that are the same measurement (weak and strong at the largest k) are run once.
Writes a table, JSON (``--json``) and a plot of efficiency against devices (``--plot``).

Devices. On the GPU machine: its GPUs, one process. NCCL's NVLink multicast (NVLS)
stays off: this module sets ``NCCL_NVLS_ENABLE=0`` (and ``NVSHMEM_DISABLE_NVLS=1``)
unless already set, because the device docs require it (a program using multicast can
put the host's shared GPUs out of service). On the CPU, get N devices with
``XLA_FLAGS=--xla_force_host_platform_device_count=N``; forced devices share the host's
cores, so CPU numbers show the partitioning overhead, not a speed-up.
"""

from __future__ import annotations

import os

# Before JAX (and through it NCCL / NVSHMEM) starts: the device machine's rules forbid
# NVLink multicast, and a child process with its own environment must keep these too.
os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
os.environ.setdefault("NVSHMEM_DISABLE_NVLS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from benchmarks._timing import device_info, time_fn, write_json  # noqa: E402
from recapa_jax.inference.correction import TIER_SETTINGS as VARIANTS  # noqa: E402

# --quick: a small model (compile time dominates on the CPU) and a small env.
QUICK_MODEL = (
    "model.d_model=16",
    "model.num_heads=2",
    "model.head_hidden=32",
    "model.score_hidden=32",
    "model.action_window=3",
    "model.subgoal_window=6",
    "model.subgoal_stride=2",
    "model.trajectory_window=12",
)
QUICK_ENV = dict(max_horizon=2, substeps=8)


def train_config(args, batch_size: int, sc):
    """The preset with ``--quick``'s model, this batch size and the synthetic data's sizes."""
    from recapa_jax.config import training_preset
    from recapa_jax.data.synthetic import model_config_for

    overrides = [*args.model_overrides, f"train.batch_size={batch_size}", "train.progress=false"]
    cfg = training_preset(args.preset, overrides)
    return cfg.replace(model=model_config_for(sc, cfg.model))


def train_point(mesh, batch_size: int, args, host_episodes, sc, host_params) -> dict:
    """Time ``inner`` x (sample + train step) on ``mesh`` with a global ``batch_size``.

    Returns ``{"median_s", "compile_s", "steps_per_s", "samples_per_s", "loss"}``
    (per-step rates: median over ``repeats`` calls of ``inner`` steps each).
    """
    from recapa_jax.data.synthetic import simple_hard_negatives
    from recapa_jax.models.recapa import Recapa
    from recapa_jax.train.loop import _fresh_state, build_phases
    from recapa_jax.train.optim import make_optimizer, stage_frozen
    from recapa_jax.train.sharding import check_divisible, replicate
    from recapa_jax.train.state import run_keys
    from recapa_jax.train.step import make_sample_fn, make_train_step

    cfg = train_config(args, batch_size, sc)
    tc = cfg.train
    check_divisible(tc.batch_size, mesh)
    episodes = replicate(host_episodes, mesh)
    model = Recapa(cfg.model)
    keys = run_keys(tc.seed)
    params = replicate(host_params, mesh)  # initialised once: it does not depend on k or B
    phase = next(p for p in build_phases(tc) if p.stage == args.stage)
    opt = make_optimizer(tc, phase.steps, stage_frozen(args.stage, phase.frozen, params), params)
    step_fn = make_train_step(model, cfg.loss, opt, args.stage, mesh)
    sample_fn = make_sample_fn(
        cfg.model,
        tc.batch_size,
        tc.num_negatives,
        simple_hard_negatives(sc.num_actions),
        keys["data"],
        args.stage == 1,
        mesh,
    )
    box = {"state": _fresh_state(params, opt, keys["train"], phase.start, mesh)}

    def unit():
        # the state is donated: carry it in a box instead of passing it to time_fn
        state = box["state"]
        for _ in range(args.inner):
            state, metrics = step_fn(state, sample_fn(episodes, state.step))
        box["state"] = state
        return metrics

    t = time_fn(unit, [()], warmup=2, repeats=args.repeats)
    step_s = t["median_s"] / args.inner
    return {
        "median_s": step_s,
        "compile_s": t["compile_s"],
        "steps_per_s": 1.0 / step_s,
        "samples_per_s": batch_size / step_s,
        "loss": float(unit()["loss"]),
    }


def rollout_point(mesh, num_envs: int, args, env, params, mc) -> dict:
    """Env steps/s of the rollout of ``num_envs`` envs split over ``mesh``."""
    from recapa_jax import rollout
    from recapa_jax.inference import CorrectionConfig, make_policy, policy_params
    from recapa_jax.train.sharding import data_sharded, replicate

    cc = CorrectionConfig(traced_tiers=False).tiers(args.variant)
    params = replicate(policy_params(params, cc), mesh)
    runner = rollout.make_runner(env, make_policy(mc, cc), args.steps, mesh=mesh)
    # keys placed beforehand, so that the timed call is the rollout alone
    keys = [
        jax.device_put(jax.random.split(jax.random.PRNGKey(s), num_envs), data_sharded(mesh))
        for s in range(2)
    ]
    t = time_fn(runner, [(k, params) for k in keys], warmup=1, repeats=args.repeats)
    return {
        "median_s": t["median_s"],
        "compile_s": t["compile_s"],
        "env_steps_per_s": num_envs * args.steps / t["median_s"],
    }


def plan(counts: list[int], args) -> list[dict]:
    """The rows to fill: (bench, scaling, devices, global size), weak then strong."""
    rows = []
    for bench, per, glob in (
        ("train", args.per_device_batch, args.global_batch),
        ("rollout", args.per_device_envs, args.global_envs),
    ):
        if bench not in args.benches:
            continue
        for scaling in ("weak", "strong"):
            for k in counts:
                size = per * k if scaling == "weak" else glob
                rows.append(dict(bench=bench, scaling=scaling, devices=k, global_size=size))
    return rows


def add_efficiency(rows: list[dict]) -> None:
    """``throughput`` / ``efficiency`` against the same (bench, scaling) on 1 device."""
    for r in rows:
        r["throughput"] = r["samples_per_s"] if r["bench"] == "train" else r["env_steps_per_s"]
    base = {(r["bench"], r["scaling"]): r["throughput"] for r in rows if r["devices"] == 1}
    for r in rows:
        b = base[(r["bench"], r["scaling"])]
        # weak: thr_k / (k thr_1); strong: (thr_k / thr_1) / k - the same expression
        r["speedup"] = r["throughput"] / b
        r["efficiency"] = r["throughput"] / (r["devices"] * b)


def print_table(rows: list[dict]) -> None:
    print(
        f"{'bench':>7} {'scaling':>7} {'devices':>7} {'global':>6} {'per-dev':>7} "
        f"{'steps/s':>9} {'throughput':>11} {'unit':>11} {'speedup':>7} {'eff':>6} "
        f"{'compile s':>9}"
    )
    for r in rows:
        steps = f"{r['steps_per_s']:.2f}" if r["bench"] == "train" else "-"
        unit = "samples/s" if r["bench"] == "train" else "env steps/s"
        print(
            f"{r['bench']:>7} {r['scaling']:>7} {r['devices']:>7} {r['global_size']:>6} "
            f"{r['global_size'] // r['devices']:>7} {steps:>9} {r['throughput']:>11.1f} "
            f"{unit:>11} {r['speedup']:>6.2f}x {r['efficiency']:>6.2f} {r['compile_s']:>9.1f}"
        )


def plot_efficiency(rows: list[dict], path: str) -> None:
    """Efficiency against devices: one panel per benchmark, weak and strong lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    benches = [b for b in ("train", "rollout") if any(r["bench"] == b for r in rows)]
    fig, axes = plt.subplots(1, len(benches), figsize=(5 * len(benches), 3.5), squeeze=False)
    counts = sorted({r["devices"] for r in rows})
    for ax, bench in zip(axes[0], benches, strict=True):
        for scaling, marker in (("weak", "o"), ("strong", "s")):
            pts = sorted(
                (r["devices"], r["efficiency"])
                for r in rows
                if r["bench"] == bench and r["scaling"] == scaling
            )
            ax.plot([k for k, _ in pts], [e for _, e in pts], marker=marker, label=scaling)
        ax.axhline(1.0, color="grey", lw=0.8, ls="--", label="ideal")
        ax.set_xscale("log", base=2)
        ax.set_xticks(counts, [str(k) for k in counts])
        ax.set_xlabel("devices")
        ax.set_ylabel("efficiency vs 1 device")
        ax.set_ylim(bottom=0)
        ax.set_title("train step (sample + step)" if bench == "train" else "eval rollout")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    dirname = os.path.dirname(path)
    if dirname:
        os.makedirs(dirname, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.scaling", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--devices", default=None, help="device counts (default 1,2,4,8; --quick 1,2)")
    p.add_argument("--benches", default="train,rollout", help="subset of train,rollout")
    p.add_argument("--per-device-batch", type=int, default=None, help="weak (default 32; quick 4)")
    p.add_argument("--per-device-envs", type=int, default=None, help="weak (default 512; quick 4)")
    p.add_argument("--global-batch", type=int, default=0, help="strong (default per-dev x max k)")
    p.add_argument("--global-envs", type=int, default=0, help="strong (default per-dev x max k)")
    p.add_argument("--preset", default="default", help="train preset (default, paper)")
    p.add_argument("--stage", type=int, default=2, choices=(1, 2), help="train stage")
    p.add_argument("--variant", default="all", choices=list(VARIANTS), help="correction tiers")
    p.add_argument("--steps", type=int, default=None, help="rollout length (default 16; quick 4)")
    p.add_argument("--inner", type=int, default=None, help="train steps per timed call (10; 2)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per point (5; 2)")
    p.add_argument("--quick", action="store_true", help="tiny CPU configuration (~1 min)")
    p.add_argument("--json", default=os.path.join("results", "scaling.json"))
    p.add_argument("--plot", default=os.path.join("results", "scaling.png"))
    args = p.parse_args(argv)
    q = args.quick
    args.devices = args.devices or ("1,2" if q else "1,2,4,8")
    args.per_device_batch = args.per_device_batch or (4 if q else 32)
    args.per_device_envs = args.per_device_envs or (4 if q else 512)
    args.steps = args.steps or (4 if q else 16)
    args.inner = args.inner or (2 if q else 10)
    args.repeats = args.repeats or (2 if q else 5)
    args.benches = args.benches.split(",")
    args.model_overrides = QUICK_MODEL if q else ()
    args.env_overrides = QUICK_ENV if q else dict(max_horizon=3)
    if set(args.benches) - {"train", "rollout"} or not args.benches:
        p.error(f"--benches must be a subset of train,rollout, got {args.benches}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    asked = sorted({int(x) for x in args.devices.split(",")} | {1})
    counts = [k for k in asked if 1 <= k <= jax.device_count()]
    skipped = [k for k in asked if k not in counts]
    kmax = max(counts)
    args.global_batch = args.global_batch or args.per_device_batch * kmax
    args.global_envs = args.global_envs or args.per_device_envs * kmax
    for name, size in (("--global-batch", args.global_batch), ("--global-envs", args.global_envs)):
        bad = [k for k in counts if size % k]
        if bad:
            raise SystemExit(f"error: {name} {size} is not divisible by device counts {bad}")

    from recapa_jax.train.sharding import make_mesh

    info = device_info()
    print(
        f"device: {info['platform']} {info['device_kind']} x{info['device_count']}, "
        f"jax {info['jax_version']}; device counts {counts}"
        + (f" (skipped {skipped}: only {jax.device_count()} devices)" if skipped else "")
    )
    devices = jax.devices()
    rows = plan(counts, args)
    ctx: dict = {}
    if "train" in args.benches:
        from recapa_jax.config import training_preset
        from recapa_jax.data.synthetic import make_synthetic_episodes, synthetic_for
        from recapa_jax.models.recapa import Recapa, init_params
        from recapa_jax.train.state import run_keys

        sc = synthetic_for(training_preset(args.preset, list(args.model_overrides)).model)
        n_eps = max(64, args.global_batch, args.per_device_batch * kmax)
        host = jax.tree.map(np.asarray, make_synthetic_episodes(n_eps, sc, seed=0))
        cfg = train_config(args, args.per_device_batch, sc)
        model = Recapa(cfg.model)
        init = jax.jit(lambda k: init_params(k, model))
        host_params = jax.tree.map(np.asarray, init(run_keys(cfg.train.seed)["init"]))
        ctx["train"] = (host, sc, host_params)
    if "rollout" in args.benches:
        from recapa_jax.config import preset, training_preset
        from recapa_jax.envs import HouseholdEnv
        from recapa_jax.models import recapa as rm
        from recapa_jax.suites import household

        env = HouseholdEnv(dataclasses.replace(preset("default").env, **args.env_overrides))
        base = training_preset("default", list(args.model_overrides)).model
        mc = dataclasses.replace(base, **household.model_sizes(env.config))
        params = jax.tree.map(np.asarray, rm.init_params(jax.random.PRNGKey(0), mc))
        ctx["rollout"] = (env, params, mc)

    done: dict = {}  # (bench, devices, global size) -> measurement, shared by weak/strong
    for r in tqdm(rows, desc="scaling points"):
        key = (r["bench"], r["devices"], r["global_size"])
        if key not in done:
            mesh = make_mesh(devices[: r["devices"]])
            if r["bench"] == "train":
                done[key] = train_point(mesh, r["global_size"], args, *ctx["train"])
            else:
                done[key] = rollout_point(mesh, r["global_size"], args, *ctx["rollout"])
        r.update(done[key])
    add_efficiency(rows)
    print_table(rows)
    config = {k: v for k, v in vars(args).items() if k not in ("json", "plot")}
    config["device_counts"] = counts
    write_json(
        args.json,
        {"device": info, "config": config, "rows": rows, "command": "benchmarks.scaling"},
    )
    plot_efficiency(rows, args.plot)
    print(f"wrote {args.json} and {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
