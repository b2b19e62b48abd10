"""Variants x seeds: the paper's ablation tables as one resumable sweep.

Per seed, the demonstrations are generated once for every variant and the evaluation
tasks are the main job's; variants with equal :func:`~recapa_jax.variants.training_key`
train once, with equal :func:`~recapa_jax.variants.evaluation_key` evaluate once.
Resumable: ``<out>/runs/<variant>_seed<seed>.json`` marks a finished pair (training
checkpoints in ``<out>/train/``). PPO trains brax PPO for as many environment steps as
the training demonstrations hold (brax rounds up to whole training steps)."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable, Sequence

import numpy as np
from tqdm.auto import tqdm

from recapa_jax import files, pipeline, suites
from recapa_jax import variants as V
from recapa_jax.baselines import ppo as P
from recapa_jax.config import ExperimentConfig
from recapa_jax.reporting.seeds import run_arrays


def run_path(out: str, name: str, seed: int, ext: str = "json") -> str:
    """A (variant, seed) pair's payload and finished marker (``json``) or per-task arrays
    (``npz``, :func:`recapa_jax.reporting.seeds.run_arrays`)."""
    return os.path.join(out, "runs", f"{name}_seed{seed}.{ext}")


class SeedContext:
    """Demonstrations, evaluation tasks and caches of one seed (built lazily);
    ``configs``: {variant: its resolved config for this seed}."""

    def __init__(
        self, seed: int, configs: dict[str, ExperimentConfig], out: str, progress: bool = True
    ):
        self.seed, self.configs, self.out, self.progress = seed, configs, out, progress
        self.trained = {}  # training_key -> (params, model, variant, forward states)
        self.fitted = {}  # (training_key, correction) -> (fitted correction, report)
        self.evaluated = {}  # evaluation_key -> result payload

    @functools.cached_property
    def data(self) -> dict:
        cfg = next(iter(self.configs.values()))
        suite = suites.get(cfg.suite)
        eps = suite.demonstrations(cfg, progress=False)
        train_eps, _ = pipeline.held_out_split(eps, cfg.data)
        need_cal = any(
            c.correction.calibrate and c.correction.any_tier and c.data.calibration
            for c in self.configs.values()
        )
        cal_eps = suite.calibration_demonstrations(cfg, progress=False) if need_cal else None
        return dict(
            train_eps=train_eps,
            calibration_eps=cal_eps,
            tasks=suite.eval_tasks(cfg),
            demo_env_steps=int(np.asarray(train_eps.lengths).sum()),
            oracle_success=float(np.mean(np.asarray(eps.success))),
        )

    def result(self, name: str) -> dict:
        variant, cfg = V.get(name), self.configs[name]
        key = V.evaluation_key(cfg, variant.kind)
        if key in self.evaluated:
            return {**self.evaluated[key], "shared_with": self.evaluated[key]["variant"]}
        res = self._ppo(cfg) if variant.kind == "ppo" else self._recapa(name, cfg)
        self.evaluated[key] = res
        return res

    def _recapa(self, name: str, cfg: ExperimentConfig) -> dict:
        d = self.data
        tkey = V.training_key(cfg)
        t0 = time.time()
        if tkey not in self.trained:
            workdir = os.path.join(self.out, "train", f"{cfg.variant}_seed{self.seed}")
            # the training bar only when the sweep shows its own (--quiet silences both);
            # train.progress is resume-safe, so this does not change the checkpoint's config
            tcfg = cfg.replace(train=cfg.train.replace(progress=self.progress))
            r = pipeline.train_model(tcfg, d["train_eps"], workdir)
            self.trained[tkey] = (r.params, r.model, cfg.variant, r.forward_states)
        params, model, trained_as, policy_states = self.trained[tkey]
        t_train = time.time() - t0
        ckey = (tkey, cfg.correction)
        if ckey not in self.fitted:
            cc, calibration = pipeline.fit_correction(
                cfg, model, params, d["calibration_eps"], policy_states
            )
            # the sweep evaluates the clean regime: the tiers are checked under it
            cc, check, ocheck = pipeline.check_on_rollouts(cfg, model, params, cc, "clean")
            self.fitted[ckey] = cc, {**calibration, "switch_check": check, "override_check": ocheck}
        cc, calibration = self.fitted[ckey]
        cc = pipeline.resolve_correction(cc, d["train_eps"])
        logs = pipeline.evaluate(cfg, model, params, cc, d["tasks"])
        return {
            **pipeline.run_summary(cfg, logs, name, self.seed),
            "calibration": calibration,
            "arrays": run_arrays(logs),
            "variant": name,
            "trained_as": trained_as,
            "experiment": cfg.to_dict(),
            "correction": dataclasses.asdict(cc),
            "train_seconds": t_train,
            "eval_seconds": time.time() - t0 - t_train,
        }

    def _ppo(self, cfg: ExperimentConfig) -> dict:
        suite = suites.get(cfg.suite)
        train_env, _ = suite.ppo_envs(cfg)
        budget = self.data["demo_env_steps"]
        per_step = cfg.ppo.env_steps_per_training_step
        t0 = time.time()
        make_pol, params, ppo_metrics = P.train_ppo(
            train_env, num_timesteps=budget, seed=self.seed, **cfg.ppo.kwargs()
        )
        t_train = time.time() - t0
        logs = suite.ppo_evaluator(cfg, make_pol, params)
        return {
            **pipeline.run_summary(cfg, logs, "ppo", self.seed),
            "arrays": run_arrays(logs),
            "variant": "ppo",
            "ppo_step_budget": budget,
            "ppo_env_steps_trained": int(math.ceil(budget / per_step) * per_step),
            "ppo_kwargs": cfg.ppo.kwargs(),
            "ppo_train_metrics": ppo_metrics,
            "train_seconds": t_train,
            "eval_seconds": time.time() - t0 - t_train,
        }


def run_pairs(
    configs: dict[int, dict[str, ExperimentConfig]],
    out: str,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> list[tuple[str, int]]:
    """Run every (variant, seed) pair of ``configs`` ({seed: {variant: config}}) that has
    no finished marker under ``out/runs/``. -> every pair of the selection."""
    pairs = [(name, seed) for seed, by_name in configs.items() for name in by_name]
    todo = [(n, s) for n, s in pairs if not os.path.exists(run_path(out, n, s))]
    echo(
        f"{len(pairs)} variant x seed pairs, {len(pairs) - len(todo)} already done, "
        f"{len(todo)} to run -> {out}"
    )
    contexts: dict[int, SeedContext] = {}
    bar = tqdm(todo, desc="variant x seed", disable=not progress, dynamic_ncols=True)
    for name, seed in bar:
        bar.set_postfix_str(f"{name} seed {seed}")
        ctx = contexts.setdefault(seed, SeedContext(seed, configs[seed], out, progress))
        t0 = time.time()
        res = dict(ctx.result(name))
        arrays = res.pop("arrays")
        d, v = ctx.data, V.get(name)
        payload = {
            **res,
            "variant": name,
            "label": v.label,
            "group": v.group,
            "kind": v.kind,
            "seed": seed,
            "demo_env_steps": d["demo_env_steps"],
            "oracle_demo_success": d["oracle_success"],
            "wall_seconds": time.time() - t0,
        }
        files.write_npz(run_path(out, name, seed, "npz"), arrays)
        files.write_json(run_path(out, name, seed), payload, indent=1)  # the marker: last
        if not progress:
            echo(f"  {name} seed {seed}: success {payload['success']['overall']['value']:.3f}")
    bar.close()
    return pairs


def load_runs(out: str, pairs: Sequence[tuple[str, int]]) -> dict[str, list[dict]]:
    """The finished payloads of ``pairs``: {variant: [payload per seed]}, each with its
    per-task arrays under ``"arrays"``."""
    per_variant: dict[str, list[dict]] = {}
    for name, seed in pairs:
        with open(run_path(out, name, seed)) as f:
            payload = json.load(f)
        with np.load(run_path(out, name, seed, "npz")) as z:
            payload["arrays"] = {k: z[k] for k in z.files}
        per_variant.setdefault(name, []).append(payload)
    return per_variant
