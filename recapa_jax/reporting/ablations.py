"""The ablation report: per-group tables over seeds, SR-vs-horizon and EPR-vs-k plots,
``summary.json``; from the finished run payloads of :func:`recapa_jax.sweep.run_pairs`."""

from __future__ import annotations

import os

from recapa_jax import files
from recapa_jax import variants as V
from recapa_jax.reporting import plots
from recapa_jax.reporting.seeds import CI_NOTE, COLUMNS, EPR_KS, aggregate
from recapa_jax.reporting.tables import ablation_markdown


def notes_for(per_variant: dict, first_cfg, n_seeds: int) -> list[str]:
    notes = [
        f"Preset `{first_cfg.preset}`, seeds {list(range(n_seeds))}; "
        f"{first_cfg.data.demos} demonstrations and {first_cfg.eval.episodes} evaluation tasks "
        "per seed, the same for every variant.",
        f"Cells: estimate [{CI_NOTE}]. 'SR minus reference' is the paired difference to "
        "the full model's row of the same table (HPCC-Full, Alignment-Full, joint, Full "
        "HPCC, ReCAPA) on the same tasks and seeds. n/a: undefined (censoring, or PAC "
        "below its support rule: see summary.json for the reason).",
    ]
    if ppo_runs := per_variant.get("ppo"):
        notes.append(
            "PPO step budget = env steps in the training demonstrations: "
            + ", ".join(
                f"seed {r['seed']}: {r['ppo_step_budget']} "
                f"(brax trained {r['ppo_env_steps_trained']})"
                for r in ppo_runs
            )
            + "; shaped reward, task in the observation."
        )
    if hiro := per_variant.get("hiro"):
        notes.append(
            "HIRO open-loop subgoal interval: "
            + ", ".join(
                f"seed {r['seed']}: {r['correction']['fixed_subgoal_interval']}" for r in hiro
            )
            + " steps."
        )
    return notes


def write_report(out: str, per_variant: dict, names, first_cfg, n_seeds: int) -> str:
    """Write ``tables.md``, the plots and ``summary.json`` under ``out``; -> the tables.

    ``per_variant``: {variant: [payload per seed, each with its per-task ``arrays``]}."""
    summary = {}
    for n, rs in per_variant.items():
        ref_name = V.GROUP_REFERENCE.get(V.get(n).group or "")
        ref = None
        if ref_name in per_variant and ref_name != n:
            by_seed = {r["seed"]: r["arrays"] for r in per_variant[ref_name]}
            if all(r["seed"] in by_seed for r in rs):
                ref = [by_seed[r["seed"]] for r in rs]
        summary[n] = aggregate([r["arrays"] for r in rs], [r["seed"] for r in rs], ref)
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(V.get(n).group or "other", []).append(n)
    labels = {n: V.get(n).label for n in names}
    notes = notes_for(per_variant, first_cfg, n_seeds)
    text = ablation_markdown(groups, summary, labels, V.GROUP_TITLES, COLUMNS, notes)
    files.write_text(os.path.join(out, "tables.md"), text)
    written = []
    for g, members in groups.items():
        # the full interval note is the tables' (too long for a plot title)
        title = f"{V.GROUP_TITLES.get(g, g)}: shaded, 95% bootstrap intervals (tables.md)"
        sr = os.path.join(out, f"sr_vs_horizon_{g}.png")
        epr = os.path.join(out, f"epr_vs_k_{g}.png")
        written.append(plots.plot_sr_vs_horizon_over_seeds(summary, members, labels, title, sr))
        written.append(plots.plot_epr_over_seeds(summary, members, labels, EPR_KS, title, epr))
    files.write_json(
        os.path.join(out, "summary.json"),
        {
            "ci": CI_NOTE,
            "groups": groups,
            "labels": labels,
            "variants": summary,
            "notes": notes,
            "plots": [os.path.basename(p) for p in written],
        },
        indent=1,
    )
    return text
