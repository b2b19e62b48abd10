"""The paper's ablation variants and baselines: the one registry.

A :class:`Variant` names one row of one of the paper's ablation tables (Table 5,
Appendix C) and is a function ``ExperimentConfig -> ExperimentConfig``
(:meth:`Variant.apply`) that changes only what its name says; ``kind`` ``"ppo"`` is brax
PPO (:mod:`recapa_jax.baselines.ppo`). :data:`GROUPS` lists each table's variants in the
paper's row order. Rows that are the full model under another table's name (HPCC-Full,
Alignment-Full, joint, Full HPCC, ReCAPA) have equal :func:`evaluation_key`, so a sweep
computes them once."""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable
from typing import Any

from recapa_jax.inference.correction import HIRO_FROM_DATA

# recapa_jax.config.ExperimentConfig: config builds on this module, so it is not imported
# here (not even for type checking: that would be an import circle)
ExperimentConfig = Any


@dataclasses.dataclass(frozen=True)
class Variant:
    """One ablation row (see the module docstring)."""

    name: str
    label: str
    group: str | None
    change: Callable[[ExperimentConfig], ExperimentConfig]
    kind: str = "recapa"
    paper: bool = True  # False: beyond the paper (flagged as such in the tables)

    def __post_init__(self):
        if self.kind not in ("recapa", "ppo"):
            raise ValueError(f"variant {self.name!r}: kind must be 'recapa' or 'ppo'")

    def apply(self, cfg: ExperimentConfig) -> ExperimentConfig:
        return dataclasses.replace(self.change(cfg), variant=self.name)


# ---- building blocks: each changes one section ------------------------------------------
def _set(section: str, **kw):
    """The change of ``kw``'s fields of one config section."""
    return lambda c: c.replace(**{section: dataclasses.replace(getattr(c, section), **kw)})


_model, _loss = functools.partial(_set, "model"), functools.partial(_set, "loss")
_correction, _train = functools.partial(_set, "correction"), functools.partial(_set, "train")


def _both(*fns):
    """The changes ``fns`` one after another."""
    return lambda c: functools.reduce(lambda acc, fn: fn(acc), fns, c)


def _keep(c):
    return c


def _correction_off(c):
    """No inference correction: the plain greedy policy (no reflection)."""
    return c.replace(correction=c.correction.off())


def _frozen_trajectory(c):
    return _train(frozen=tuple(sorted({*c.train.frozen, "trajectory"})))(c)


def _forward_scores(c):
    """Beyond the paper: the action tier scores its candidates by the forward head's
    predicted progress, fitted on executed counterfactuals of the policy's own rollouts
    (train.forward_tasks fresh training tasks)."""
    return c.replace(
        model=dataclasses.replace(c.model, forward_head=True),
        train=dataclasses.replace(c.train, forward_tasks=c.train.forward_tasks or 192),
        correction=dataclasses.replace(c.correction, action_score="forward"),
    )


def _hiro(c):
    """HIRO: subgoals advance every N steps, open loop; the action and trajectory tiers
    and the subgoal tier's learned switch are off, completion markers are ignored."""
    return c.replace(
        correction=dataclasses.replace(c.correction.off(), fixed_subgoal_interval=HIRO_FROM_DATA)
    )


def _separate(order: tuple[str, str, str]):
    """Stage 2 in three phases (thirds), each training one level (the others frozen)."""

    def f(c):
        n = c.train.stage2_total
        a = max(n // 3, 1)
        steps = (a, a, max(n - 2 * a, 1))
        phases = tuple(
            (s, tuple(g for g in order if g != lv)) for s, lv in zip(steps, order, strict=True)
        )
        return _train(stage2_phases=phases)(c)

    return f


_NO_RANKING = _loss(lambda_rank_action=0.0, lambda_rank_trajectory=0.0)
_PAPER_CORRECTION = _both(
    _model(prompt_tokens="trainable", subgoal_window_mode="previous"),
    _NO_RANKING,
    _correction(calibrate=False, switch_confirm=1, reversible=False),
)

_NO_SUBGOAL = _model(use_subgoal_level=False)
_NO_TRAJ = _both(_model(use_trajectory_level=False), _loss(alignment="none"))
_NO_PRED = _loss(use_prediction=False)
_ONE_LEVEL_LOSS = _loss(alignment="none", use_prediction=False)
_NO_HPCC = _both(_model(use_subgoal_level=False, use_trajectory_level=False), _ONE_LEVEL_LOSS)
_FLAT_HEAD = _both(
    _model(flat_head=True, use_subgoal_level=False, use_trajectory_level=False), _ONE_LEVEL_LOSS
)
_BOTTOM_UP = _separate(("action", "subgoal", "trajectory"))
_TOP_DOWN = _separate(("trajectory", "subgoal", "action"))
_PARALLEL = _model(stop_gradient_between_levels=True)


V = Variant
# the registry in the paper's row order
_ROWS = (
    V("full", "ReCAPA (full)", None, _keep),
    # Table 5 (top) + Appendix C layer ablation (Table 7)
    V("wo_hpcc", "w/o-HPCC", "levels", _NO_HPCC),
    V("hpcc_as", "HPCC-AS", "levels", _NO_TRAJ),
    V("hpcc_at", "HPCC-AT", "levels", _NO_SUBGOAL),
    V("hpcc_st", "HPCC-ST", "levels", _model(use_action_level=False)),
    V("wo_subgoal_level", "w/o Subgoal-Level", "levels", _NO_SUBGOAL),
    V("wo_trajectory_level", "w/o Trajectory-Level", "levels", _NO_TRAJ),
    V("flat_head", "FlatHead", "levels", _FLAT_HEAD),
    V("hpcc_full", "HPCC-Full", "levels", _keep),
    # Table 5 (bottom)
    V("wo_alignment", "w/o-Alignment", "alignment", _loss(alignment="none", use_score=False)),
    V("sinkhorn_only", "Sinkhorn", "alignment", _loss(use_score=False)),
    V("score_field_only", "Score-field", "alignment", _loss(alignment="none")),
    V("kl_score_field", "KL + score-field", "alignment", _loss(alignment="kl")),
    V("alignment_full", "Alignment-Full", "alignment", _keep),
    # Appendix C coupling strategy (Table 8)
    V("separate_bottomup", "Separate-BottomUp", "coupling", _BOTTOM_UP),
    V("separate_parallel", "Separate-Parallel", "coupling", _PARALLEL),
    V("separate_topdown", "Separate-TopDown", "coupling", _TOP_DOWN),
    V("frozen_traj_level", "Frozen Traj-Level", "coupling", _frozen_trajectory),
    V("joint", "ReCAPA (joint)", "coupling", _keep),
    # Appendix C prediction and reflection (Table 9)
    V("wo_pred_and_refl", "w/o pred and refl", "prediction", _both(_NO_PRED, _correction_off)),
    V("only_pred", "Only Prediction (no refl)", "prediction", _correction_off),
    V("only_refl", "Only Reflection (no pred)", "prediction", _NO_PRED),
    V("full_hpcc", "Full HPCC (pred + refl)", "prediction", _keep),
    # Table 5 baselines, with ReCAPA as the reference row
    V("ppo", "PPO", "baselines", _keep, kind="ppo"),
    V("hiro", "HIRO", "baselines", _hiro),
    V("recapa", "ReCAPA", "baselines", _keep),
    # the correction's fixes: each one undone, and one step beyond the paper
    V(
        "paper_correction",
        "Paper correction: trainable nu, window off by one step, no ranking, hand-set",
        "correction",
        _PAPER_CORRECTION,
    ),
    V(
        "nu_frozen",
        "nu from a frozen text encoder (vs stop-gradient)",
        "correction",
        _model(prompt_tokens="frozen"),
    ),
    V("paper_losses", "No ranking losses (the paper's loss)", "correction", _NO_RANKING),
    V(
        "uncalibrated",
        "Hand-set thresholds, no gates (the paper's numbers)",
        "correction",
        _correction(calibrate=False),
    ),
    V(
        "on_policy_scores",
        "Scores fine-tuned on the policy's own states (beyond paper)",
        "correction",
        _train(on_policy_rounds=1),
        paper=False,
    ),
    V(
        "forward_scores",
        "Action tier scored by predicted progress, fitted on executed counterfactuals",
        "correction",
        _forward_scores,
        paper=False,
    ),
    V("correction_full", "ReCAPA with every fix", "correction", _keep),
)
del V
VARIANTS: dict[str, Variant] = {}
GROUPS: dict[str, list[str]] = {}
# per table: the full model's row (what a variant's paired difference is against), title
_TABLES = {
    "levels": ("hpcc_full", "HPCC levels (Table 5 top, Table 7)"),
    "alignment": ("alignment_full", "Alignment (Table 5 bottom)"),
    "coupling": ("joint", "Coupling strategy (Table 8)"),
    "prediction": ("full_hpcc", "Prediction and reflection (Table 9)"),
    "baselines": ("recapa", "Baselines (Table 5)"),
    "correction": ("correction_full", "The correction's fixes (not in the paper's tables)"),
}
GROUP_REFERENCE = {g: ref for g, (ref, _) in _TABLES.items()}
GROUP_TITLES = {g: title for g, (_, title) in _TABLES.items()}


def register(variant: Variant) -> Variant:
    """Add a variant (a new ablation or baseline) to the registry; names are unique."""
    if variant.name in VARIANTS:
        raise ValueError(f"variant {variant.name!r} is already registered")
    VARIANTS[variant.name] = variant
    if variant.group is not None:
        GROUPS.setdefault(variant.group, []).append(variant.name)
    return variant


for _row in _ROWS:
    register(_row)


def get(name: str) -> Variant:
    if name not in VARIANTS:
        raise ValueError(
            f"unknown variant {name!r}; expected one of {', '.join(VARIANTS)}, a group "
            f"({', '.join(GROUPS)}) or 'all'"
        )
    return VARIANTS[name]


def resolve(selection: str | list[str]) -> list[str]:
    """``"all"``, a group name, a variant name, or a comma list of those -> names
    (registry order, no duplicates). Raises ValueError naming every unknown item."""
    items = selection.split(",") if isinstance(selection, str) else list(selection)
    items = [s.strip() for s in items if s.strip()]
    if not items:
        raise ValueError("no variants selected")
    chosen, unknown = set(), []
    for it in items:
        if it == "all":
            chosen |= {n for n, v in VARIANTS.items() if v.group is not None}
        elif it in GROUPS:
            chosen |= set(GROUPS[it])
        elif it in VARIANTS:
            chosen.add(it)
        else:
            unknown.append(it)
    if unknown:
        raise ValueError(
            f"unknown variant(s) {unknown}; known variants: {', '.join(VARIANTS)}; "
            f"groups: {', '.join(GROUPS)}; or 'all'"
        )
    return [n for n in VARIANTS if n in chosen]


# ---- what a variant changes; when two runs are the same ----------------------------------
_LABELS = ("preset", "variant")


def _flat(cfg) -> dict:
    out = {}
    for section, value in cfg.to_dict().items():
        if isinstance(value, dict):
            out.update({f"{section}.{k}": v for k, v in value.items()})
        elif section not in _LABELS:
            out[section] = value
    return out


def config_diff(variant: Variant, base: ExperimentConfig) -> dict:
    """``{"section.field": (full value, variant value)}`` for every field the variant
    changes relative to the full run built from ``base``."""
    full, mine = _flat(get("full").apply(base)), _flat(variant.apply(base))
    return {k: (full[k], mine[k]) for k in full if full[k] != mine[k]}


def training_key(cfg: ExperimentConfig) -> str:
    """Equal for runs whose trained parameters are identical: the training sections plus
    what determines the demonstrations (suite, env, data, seed). JSON text."""
    d = cfg.to_dict()
    keep = ("model", "loss", "train", "env", "data", "suite", "seed")
    return json.dumps({k: d[k] for k in keep}, sort_keys=True)


def evaluation_key(cfg: ExperimentConfig, kind: str = "recapa") -> str:
    """Equal for runs whose training and evaluation are identical. JSON text."""
    d = {k: v for k, v in cfg.to_dict().items() if k not in _LABELS}
    if kind == "ppo":
        d = {k: d[k] for k in ("ppo", "env", "data", "eval", "suite", "seed")}
    else:
        d.pop("ppo")
    return json.dumps({"kind": kind, **d}, sort_keys=True)
