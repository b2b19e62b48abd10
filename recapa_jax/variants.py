"""The paper's ablation variants and baselines as named, selectable specs.

A :class:`VariantSpec` names one row of one of the paper's ablation tables (Table 5:
HPCC levels and alignment; Appendix C: layer ablation, coupling strategy, prediction
and reflection) and says how to obtain it from the full ReCAPA run:

- ``train_variant``: the training-side change, a name in
  :data:`recapa_jax.train.config.VARIANTS` (model / loss / train configuration), or
  ``None`` for the PPO baseline;
- ``correction``: the inference-side change, a function ``CorrectionConfig ->
  CorrectionConfig`` applied to the run's correction settings;
- ``kind``: ``"recapa"`` (trained with :func:`recapa_jax.train.loop.train`, evaluated
  with :func:`recapa_jax.inference.make_policy`) or ``"ppo"`` (brax PPO through
  :mod:`recapa_jax.baselines.ppo`).

:data:`GROUPS` lists the variants of each table in the paper's row order;
:func:`resolve` turns a command-line selection (``all``, a group name, or a comma list
of names) into names, failing loudly on unknown ones. :func:`config_diff` and
:func:`correction_diff` say which fields a spec changes relative to the full run (the
tests check each changes only what its name says).

Several rows are the full model under another table's name (HPCC-Full,
Alignment-Full, joint coupling, Full HPCC, ReCAPA): they are separate specs with the
same training and correction, so :func:`equivalence_key` is equal and a runner can
compute them once.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

from recapa_jax.inference.correction import CorrectionConfig
from recapa_jax.train import config as train_config

# Open-loop subgoal interval of the HIRO baseline when the runner does not derive one
# from the demonstrations (experiments.ablations uses the mean expert steps per subgoal).
HIRO_INTERVAL = 4


def keep(cc: CorrectionConfig) -> CorrectionConfig:
    """The run's correction unchanged (all three tiers as configured)."""
    return cc


def correction_off(cc: CorrectionConfig) -> CorrectionConfig:
    """No inference correction: the plain greedy policy (no reflection)."""
    return cc.off()


def hiro_correction(cc: CorrectionConfig, interval: int = HIRO_INTERVAL) -> CorrectionConfig:
    """HIRO: subgoals advance every ``interval`` steps, open loop.

    The action and trajectory tiers are off, and so is the subgoal tier's learned
    switch (a closed-loop subgoal change would not be open loop); the planner's
    completion markers are ignored (``fixed_subgoal_interval`` in the policy).
    """
    if interval < 1:
        raise ValueError(f"HIRO interval must be >= 1, got {interval}")
    return dataclasses.replace(cc.off(), fixed_subgoal_interval=int(interval))


@dataclasses.dataclass(frozen=True)
class VariantSpec:
    """One ablation row. See the module docstring."""

    name: str
    label: str
    group: str
    train_variant: str | None
    correction: Callable[[CorrectionConfig], CorrectionConfig] = keep
    kind: str = "recapa"

    def __post_init__(self):
        if self.kind not in ("recapa", "ppo"):
            raise ValueError(
                f"VariantSpec {self.name!r}: kind must be 'recapa' or 'ppo', got {self.kind!r}"
            )
        if self.kind == "recapa" and self.train_variant not in train_config.VARIANTS:
            raise ValueError(
                f"VariantSpec {self.name!r}: train_variant {self.train_variant!r} is not in "
                f"recapa_jax.train.config.VARIANTS ({sorted(train_config.VARIANTS)})"
            )
        if self.kind == "ppo" and self.train_variant is not None:
            raise ValueError(f"VariantSpec {self.name!r}: a PPO spec has train_variant=None")

    def experiment_config(
        self, base: train_config.ExperimentConfig
    ) -> train_config.ExperimentConfig:
        """The training configuration: ``base`` (the full run) with this spec's change."""
        if self.kind != "recapa":
            raise ValueError(f"{self.name!r} is a {self.kind} baseline; it has no ReCAPA config")
        return train_config.variant(base, self.train_variant)

    def correction_config(self, base: CorrectionConfig) -> CorrectionConfig:
        return self.correction(base)


def _specs() -> dict[str, VariantSpec]:
    S = VariantSpec
    rows = [
        # Table 5 (top) + Appendix C layer ablation (Table 7)
        S("wo_hpcc", "w/o-HPCC", "levels", "wo_hpcc"),
        S("hpcc_as", "HPCC-AS", "levels", "hpcc_as"),
        S("hpcc_at", "HPCC-AT", "levels", "hpcc_at"),
        S("hpcc_st", "HPCC-ST", "levels", "hpcc_st"),
        S("wo_subgoal_level", "w/o Subgoal-Level", "levels", "wo_subgoal_level"),
        S("wo_trajectory_level", "w/o Trajectory-Level", "levels", "wo_trajectory_level"),
        S("flat_head", "FlatHead", "levels", "flat_head"),
        S("hpcc_full", "HPCC-Full", "levels", "full"),
        # Table 5 (bottom)
        S("wo_alignment", "w/o-Alignment", "alignment", "wo_alignment"),
        S("sinkhorn_only", "Sinkhorn", "alignment", "sinkhorn_only"),
        S("score_field_only", "Score-field", "alignment", "score_field_only"),
        S("kl_score_field", "KL + score-field", "alignment", "kl_score_field"),
        S("alignment_full", "Alignment-Full", "alignment", "full"),
        # Appendix C coupling strategy (Table 8)
        S("separate_bottomup", "Separate-BottomUp", "coupling", "separate_bottomup"),
        S("separate_parallel", "Separate-Parallel", "coupling", "separate_parallel"),
        S("separate_topdown", "Separate-TopDown", "coupling", "separate_topdown"),
        S("frozen_traj_level", "Frozen Traj-Level", "coupling", "frozen_traj_level"),
        S("joint", "ReCAPA (joint)", "coupling", "full"),
        # Appendix C prediction and reflection (Table 9)
        S(
            "wo_pred_and_refl",
            "w/o pred and refl",
            "prediction",
            "wo_pred_and_refl",
            correction_off,
        ),
        S("only_pred", "Only Prediction (no refl)", "prediction", "only_pred", correction_off),
        S("only_refl", "Only Reflection (no pred)", "prediction", "only_refl"),
        S("full_hpcc", "Full HPCC (pred + refl)", "prediction", "full"),
        # Table 5 baselines, with ReCAPA as the reference row
        S("ppo", "PPO", "baselines", None, keep, "ppo"),
        S("hiro", "HIRO", "baselines", "full", hiro_correction),
        S("recapa", "ReCAPA", "baselines", "full"),
    ]
    return {s.name: s for s in rows}


SPECS: dict[str, VariantSpec] = _specs()
GROUPS: dict[str, list[str]] = {}
for _s in SPECS.values():
    GROUPS.setdefault(_s.group, []).append(_s.name)
del _s
GROUP_TITLES = {
    "levels": "HPCC levels (Table 5 top, Table 7)",
    "alignment": "Alignment (Table 5 bottom)",
    "coupling": "Coupling strategy (Table 8)",
    "prediction": "Prediction and reflection (Table 9)",
    "baselines": "Baselines (Table 5)",
}


def get(name: str) -> VariantSpec:
    if name not in SPECS:
        raise ValueError(
            f"unknown variant {name!r}; expected one of {sorted(SPECS)} "
            f"or a group ({', '.join(GROUPS)}) or 'all'"
        )
    return SPECS[name]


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
            chosen |= set(SPECS)
        elif it in GROUPS:
            chosen |= set(GROUPS[it])
        elif it in SPECS:
            chosen.add(it)
        else:
            unknown.append(it)
    if unknown:
        raise ValueError(
            f"unknown variant(s) {unknown}; known variants: {', '.join(SPECS)}; "
            f"groups: {', '.join(GROUPS)}; or 'all'"
        )
    return [n for n in SPECS if n in chosen]


def _flat(cfg) -> dict:
    out = {}
    for section in ("model", "loss", "train"):
        for k, v in dataclasses.asdict(getattr(cfg, section)).items():
            out[f"{section}.{k}"] = v
    return out


def config_diff(spec: VariantSpec, base: train_config.ExperimentConfig) -> dict:
    """``{"section.field": (full value, spec value)}`` for every training field the spec
    changes relative to the full run built from ``base`` (``variant`` name excluded)."""
    if spec.kind != "recapa":
        return {}
    full = _flat(train_config.variant(base, "full"))
    mine = _flat(spec.experiment_config(base))
    return {k: (full[k], mine[k]) for k in full if full[k] != mine[k]}


def correction_diff(spec: VariantSpec, base: CorrectionConfig | None = None) -> dict:
    """``{field: (base value, spec value)}`` for every CorrectionConfig field changed."""
    base = base or CorrectionConfig()
    a, b = dataclasses.asdict(base), dataclasses.asdict(spec.correction(base))
    return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


def equivalence_key(
    spec: VariantSpec, base: train_config.ExperimentConfig, correction: CorrectionConfig
) -> str:
    """Equal for specs whose training and evaluation are identical (JSON text)."""
    if spec.kind == "ppo":
        return json.dumps({"kind": "ppo"})
    cfg = spec.experiment_config(base).replace(variant="")
    return json.dumps(
        {
            "kind": spec.kind,
            "train": cfg.to_dict(),
            "correction": dataclasses.asdict(spec.correction(correction)),
        },
        sort_keys=True,
    )


def training_key(spec: VariantSpec, base: train_config.ExperimentConfig) -> str:
    """Equal for specs whose trained parameters are identical (JSON text)."""
    return json.dumps(spec.experiment_config(base).replace(variant="").to_dict(), sort_keys=True)
