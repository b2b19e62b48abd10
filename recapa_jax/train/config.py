"""TrainConfig, the experiment config (model + loss + train), presets, command-line
overrides and the paper's ablation variants as configuration.

Presets:

- ``default``: small enough to train on a 2-core CPU in a few minutes and still learn
  (d_model 64, one layer per module, 100 + 400 steps, AdamW lr 2e-3; the main job's
  default preset adds more steps and data on top, see experiments/train_mjx.py).
- ``paper``: Appendix A: AdamW lr 1e-4, weight decay 0.01, batch 32, cosine schedule
  with 1,000 linear warm-up steps, 200k steps in total (20k stage 1 + 180k stage 2),
  a bigger model (d_model 256, two layers per module).

Variants (:data:`VARIANTS`, :func:`variant`) express every ablation of the paper as a
change of configuration.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass

from recapa_jax.losses.total import LossConfig
from recapa_jax.models.config import PARAM_GROUPS, ModelConfig, paper_model_config


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, schedule, checkpoint and logging settings.

    ``frozen`` names parameter groups ("text", "action", "subgoal", "trajectory") or
    top-level module names whose parameters stay fixed during stage 2 (stage 1 trains
    only the window encoders). ``stage2_phases`` replaces stage 2 by a sequence of
    ``(steps, frozen)`` phases (the Separate-* stage orders); each phase starts a fresh
    optimiser state and schedule.
    """

    seed: int = 0
    batch_size: int = 32
    num_negatives: int = 2
    learning_rate: float = 2e-3
    weight_decay: float = 0.01
    b1: float = 0.9
    b2: float = 0.999
    warmup_steps: int = 50
    grad_clip: float = 1.0  # global-norm clip; 0 = off
    stage1_steps: int = 100
    stage2_steps: int = 400
    # subgoal-start steps are drawn (1 + boundary_weight) times as often (make_batch)
    boundary_weight: float = 0.0
    frozen: tuple[str, ...] = ()
    stage2_phases: tuple[tuple[int, tuple[str, ...]], ...] = ()
    checkpoint_every: int = 0  # 0 = only at the end (when a workdir is given)
    keep: int = 3
    log_every: int = 50
    progress: bool = True

    def __post_init__(self):
        object.__setattr__(self, "frozen", tuple(self.frozen))
        object.__setattr__(
            self,
            "stage2_phases",
            tuple((int(n), tuple(fr)) for n, fr in self.stage2_phases),
        )
        for name in ("batch_size", "log_every", "keep"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "num_negatives",
            "warmup_steps",
            "stage1_steps",
            "stage2_steps",
            "checkpoint_every",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.boundary_weight < 0:
            raise ValueError(
                f"TrainConfig.boundary_weight must be >= 0, got {self.boundary_weight}"
            )
        if self.learning_rate <= 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError(
                f"bad optimiser settings: learning_rate={self.learning_rate}, "
                f"weight_decay={self.weight_decay}, grad_clip={self.grad_clip}"
            )
        for n, _ in self.stage2_phases:
            if n <= 0:
                raise ValueError(f"TrainConfig.stage2_phases steps must be > 0, got {n}")
        if self.total_steps == 0:
            raise ValueError("TrainConfig: stage1_steps + stage-2 steps must be > 0")

    @property
    def stage2_total(self) -> int:
        if self.stage2_phases:
            return sum(n for n, _ in self.stage2_phases)
        return self.stage2_steps

    @property
    def total_steps(self) -> int:
        return self.stage1_steps + self.stage2_total

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class ExperimentConfig:
    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    preset: str = "default"
    variant: str = "full"

    def replace(self, **changes) -> ExperimentConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> ExperimentConfig:
        return cls(
            model=ModelConfig(**d["model"]),
            loss=LossConfig(**{**d["loss"], "sigmas": tuple(d["loss"]["sigmas"])}),
            train=TrainConfig(**d["train"]),
            preset=d.get("preset", "default"),
            variant=d.get("variant", "full"),
        )


def default_config() -> ExperimentConfig:
    return ExperimentConfig()


def paper_config() -> ExperimentConfig:
    return ExperimentConfig(
        model=paper_model_config(),
        loss=LossConfig(),
        train=TrainConfig(
            batch_size=32,
            num_negatives=8,
            learning_rate=1e-4,
            weight_decay=0.01,
            warmup_steps=1000,
            stage1_steps=20_000,
            stage2_steps=180_000,
            checkpoint_every=5_000,
            keep=3,
            log_every=100,
        ),
        preset="paper",
    )


PRESETS = {"default": default_config, "paper": paper_config}


def get_config(
    preset: str = "default", overrides: typing.Sequence[str] = (), variant_name: str = "full"
) -> ExperimentConfig:
    """A preset, then an ablation variant, then ``section.field=value`` overrides."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    cfg = variant(PRESETS[preset](), variant_name)
    return apply_overrides(cfg, overrides)


# ---- command-line overrides --------------------------------------------------------------
def _parse_value(text: str, annotation: str, current):
    ann = str(annotation)
    if ann.startswith("tuple") or isinstance(current, tuple):
        if "tuple[int" in ann and "tuple[str" in ann:  # stage2_phases: JSON
            return tuple((n, tuple(fr)) for n, fr in json.loads(text))
        items = [t for t in text.split(",") if t != ""]
        if "float" in ann:
            return tuple(float(t) for t in items)
        return tuple(items)
    if isinstance(current, bool) or ann == "bool":
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {text!r}")
    if isinstance(current, int) or ann == "int":
        return int(text)
    if isinstance(current, float) or ann == "float":
        return float(text)
    return text


def apply_overrides(cfg: ExperimentConfig, overrides: typing.Sequence[str]) -> ExperimentConfig:
    """Apply ``["model.d_model=128", "train.stage2_steps=100", "loss.sigmas=0.05,0.1"]``."""
    sections = {"model": cfg.model, "loss": cfg.loss, "train": cfg.train}
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ValueError(f"override {item!r} must look like section.field=value")
        key, text = item.split("=", 1)
        section, field = key.split(".", 1)
        if section not in sections:
            raise ValueError(f"override {item!r}: unknown section {section!r} (model/loss/train)")
        obj = sections[section]
        fields = {f.name: f for f in dataclasses.fields(obj)}
        if field not in fields:
            raise ValueError(
                f"override {item!r}: {type(obj).__name__} has no field {field!r}; "
                f"fields: {sorted(fields)}"
            )
        value = _parse_value(text, fields[field].type, getattr(obj, field))
        sections[section] = dataclasses.replace(obj, **{field: value})
    return dataclasses.replace(cfg, **sections)


# ---- ablation variants ---------------------------------------------------------------------
def _thirds(n: int) -> tuple[int, int, int]:
    a = max(n // 3, 1)
    return a, a, max(n - 2 * a, 1)


def variant(cfg: ExperimentConfig, name: str) -> ExperimentConfig:
    """The paper's ablation ``name`` applied to ``cfg`` (see :data:`VARIANTS`)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; expected one of {sorted(VARIANTS)}")
    m, lo, tr = cfg.model, cfg.loss, cfg.train
    if name in ("full", "only_pred"):
        pass
    elif name in ("wo_subgoal_level", "hpcc_at"):
        m = m.replace(use_subgoal_level=False)
    elif name in ("wo_trajectory_level", "hpcc_as"):
        m = m.replace(use_trajectory_level=False)
        lo = lo.replace(alignment="none")
    elif name == "hpcc_st":
        m = m.replace(use_action_level=False)
    elif name == "wo_hpcc":
        m = m.replace(use_subgoal_level=False, use_trajectory_level=False)
        lo = lo.replace(alignment="none", use_prediction=False)
    elif name == "flat_head":
        m = m.replace(flat_head=True, use_subgoal_level=False, use_trajectory_level=False)
        lo = lo.replace(alignment="none", use_prediction=False)
    elif name == "frozen_traj_level":
        tr = tr.replace(frozen=tuple(sorted(set(tr.frozen) | {"trajectory"})))
    elif name in ("separate_bottomup", "separate_topdown"):
        order = ["action", "subgoal", "trajectory"]
        if name == "separate_topdown":
            order.reverse()
        steps = _thirds(tr.stage2_total)
        phases = tuple(
            (n, tuple(g for g in order if g != lv)) for n, lv in zip(steps, order, strict=True)
        )
        tr = tr.replace(stage2_phases=phases)
    elif name == "separate_parallel":
        m = m.replace(stop_gradient_between_levels=True)
    elif name == "wo_alignment":
        lo = lo.replace(alignment="none", use_score=False)
    elif name == "sinkhorn_only":
        lo = lo.replace(use_score=False)
    elif name == "score_field_only":
        lo = lo.replace(alignment="none")
    elif name == "kl_score_field":
        lo = lo.replace(alignment="kl")
    elif name in ("wo_pred", "only_refl", "wo_pred_and_refl"):
        lo = lo.replace(use_prediction=False)
    return dataclasses.replace(cfg, model=m, loss=lo, train=tr, variant=name)


VARIANTS = {
    "full": "ReCAPA / HPCC-Full / Alignment-Full / Full HPCC",
    "wo_subgoal_level": "w/o Subgoal-Level (action level predicts the trajectory level)",
    "hpcc_at": "HPCC-AT: action + trajectory levels",
    "wo_trajectory_level": "w/o Trajectory-Level (no trajectory encoder, no Sinkhorn)",
    "hpcc_as": "HPCC-AS: action + subgoal levels",
    "hpcc_st": "HPCC-ST: subgoal + trajectory levels (action encoder only feeds the head)",
    "wo_hpcc": "w/o HPCC: action level only, no cross-level prediction",
    "flat_head": "FlatHead: one causal decoder over the whole prefix, no hierarchy",
    "frozen_traj_level": "Frozen Traj-Level: trajectory encoder frozen in stage 2",
    "separate_bottomup": "Separate-BottomUp: stage 2 trains action, then subgoal, then traj",
    "separate_topdown": "Separate-TopDown: stage 2 trains traj, then subgoal, then action",
    "separate_parallel": "Separate-Parallel: no gradient between levels",
    "wo_alignment": "w/o Alignment: no Sinkhorn, no score field",
    "sinkhorn_only": "Sinkhorn alignment only (no score field)",
    "score_field_only": "Score-field alignment only (no Sinkhorn)",
    "kl_score_field": "KL + Score-field: KL replaces Sinkhorn",
    "wo_pred": "no prediction loss",
    "only_refl": "Only refl (no pred): no prediction loss, inference correction on",
    "only_pred": "Only Prediction: training as full, inference correction off",
    "wo_pred_and_refl": "w/o pred and refl: no prediction loss, inference correction off",
}

GROUP_NAMES = tuple(PARAM_GROUPS)
