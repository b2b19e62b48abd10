"""What determines the trained parameters: :class:`TrainConfig` (optimisation, schedule,
checkpoints) and :class:`TrainingConfig` (model + loss + train sections together).

The dataclass defaults are the library's small CPU configuration (d_model 64, one layer
per module, 100 + 400 steps, AdamW lr 2e-3): small enough to train on a 2-core CPU in a
few minutes and still learn. :func:`paper_train_config` holds the paper's optimiser
(Appendix A). Experiment presets, overrides and ablation variants are built on top of
these in :mod:`recapa_jax.config` and :mod:`recapa_jax.variants`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

from recapa_jax.losses.total import LossConfig
from recapa_jax.models.config import ModelConfig

# TrainConfig fields that may change between a run and its resumption (logging and
# checkpoint cadence: a resumed run repeats the same steps whatever they are). The
# checkpoint's config check and the results manifest's identity both leave them out.
RESUME_SAFE_FIELDS = ("log_every", "progress", "checkpoint_every", "keep")
# TrainConfig fields of the stages after stage 2 (on-policy rounds, the forward head): a
# stage-1/2 checkpoint does not depend on them, so its config check leaves them out (a
# plain run's checkpoint resumes into a run that adds those stages)
LATER_STAGE_FIELDS = (
    "on_policy_rounds on_policy_episodes on_policy_steps on_policy_max_steps on_policy_target "
    "forward_tasks forward_inject_prob forward_steps"
).split()

_POSITIVE = ("batch_size", "log_every", "keep", "val_every")
_NON_NEGATIVE = (
    "num_negatives warmup_steps stage1_steps stage2_steps checkpoint_every on_policy_rounds "
    "on_policy_episodes on_policy_steps on_policy_max_steps forward_tasks forward_steps "
    "patience boundary_weight"
).split()


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, schedule, checkpoint and logging settings.

    ``frozen`` names parameter groups ("text", "action", "subgoal", "trajectory") or
    top-level module names whose parameters stay fixed during stage 2 (stage 1 trains
    only the window encoders). ``stage2_phases`` replaces stage 2 by a sequence of
    ``(steps, frozen)`` phases (the Separate-* stage orders); each phase starts a fresh
    optimiser state and schedule. ``stage2_epochs`` > 0 sets the (single) stage 2's length
    in epochs instead (:func:`recapa_jax.train.loop.steps_per_epoch` steps each).

    Validation (stage 2 only; on when ``val_fraction`` > 0): that fraction of the training
    demonstrations' episodes is kept out of training (the pipeline's split) and their
    expert-step accuracy measured every ``val_every`` stage-2 steps and at its end; the
    run returns the best parameters and stops after ``patience`` validations without
    improvement (0 = never).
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
    # ModelConfig.memory: rows of packed whole episodes per stage-2 step (behaviour
    # cloning on all their steps; the window losses on batch_size anchors among them)
    sequence_rows: int = 8
    frozen: tuple[str, ...] = ()
    stage2_phases: tuple[tuple[int, tuple[str, ...]], ...] = ()
    stage2_epochs: float = 0.0  # 0 = stage2_steps
    val_fraction: float = 0.0  # 0 = no validation split, no early stopping
    val_every: int = 50
    patience: int = 5
    # beyond the paper: rounds of (roll the plain policy out on on_policy_episodes fresh
    # training tasks, each cut at on_policy_max_steps (0: uncut); the oracle labels the
    # states it visits; fine-tune on_policy_steps). on_policy_target "scores": the
    # correction's scores alone, on this round's visits and the demonstrations; "policy"
    # (DAgger): the whole model by the stage-2 loss, on every round's visits so far and
    # the demonstrations, behaviour cloning towards the oracle's labels
    on_policy_rounds: int = 0
    on_policy_episodes: int = 256
    on_policy_steps: int = 300
    on_policy_max_steps: int = 0
    on_policy_target: str = "scores"
    # beyond the paper: after training, fit ModelConfig.forward_head on executed
    # counterfactuals of the plain policy's rollouts of this many fresh training tasks
    # (half of them with errors injected at forward_inject_prob per step; 0 = no forward
    # stage), for forward_steps Adam steps
    forward_tasks: int = 0
    forward_inject_prob: float = 0.1
    forward_steps: int = 2000
    checkpoint_every: int = 0  # 0 = only at the end (when a workdir is given)
    keep: int = 3
    log_every: int = 50
    progress: bool = True

    def __post_init__(self):
        object.__setattr__(self, "frozen", tuple(self.frozen))
        phases = tuple((int(n), tuple(fr)) for n, fr in self.stage2_phases)
        object.__setattr__(self, "stage2_phases", phases)
        for name in (*_POSITIVE, *_NON_NEGATIVE):
            value, positive = getattr(self, name), name in _POSITIVE
            if value < 0 or (positive and value == 0):
                raise ValueError(
                    f"TrainConfig.{name} must be {'>' if positive else '>='} 0, got {value}"
                )
        if self.on_policy_target not in ("scores", "policy"):
            raise ValueError(
                f"TrainConfig.on_policy_target must be 'scores' or 'policy', got "
                f"{self.on_policy_target!r}"
            )
        if not 0.0 <= self.forward_inject_prob <= 1.0:
            raise ValueError(
                f"TrainConfig.forward_inject_prob must be in [0, 1], got {self.forward_inject_prob}"
            )
        if self.learning_rate <= 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError(
                f"bad optimiser settings: learning_rate={self.learning_rate}, "
                f"weight_decay={self.weight_decay}, grad_clip={self.grad_clip}"
            )
        if (n := next((n for n, _ in phases if n <= 0), None)) is not None:
            raise ValueError(f"TrainConfig.stage2_phases steps must be > 0, got {n}")
        if not 0 <= self.val_fraction < 1 or self.stage2_epochs < 0:
            raise ValueError(
                f"TrainConfig.val_fraction must be in [0, 1) and stage2_epochs >= 0, got "
                f"{self.val_fraction} and {self.stage2_epochs}"
            )
        if self.stage2_epochs and self.stage2_phases:
            raise ValueError(
                "TrainConfig: stage2_epochs gives one stage-2 phase's length, "
                "stage2_phases their own: set one of them"
            )
        if self.total_steps == 0 and not self.stage2_epochs:
            raise ValueError("TrainConfig: stage1_steps + stage-2 steps must be > 0")

    @property
    def stage2_total(self) -> int:
        return sum(n for n, _ in self.stage2_phases) if self.stage2_phases else self.stage2_steps

    @property
    def total_steps(self) -> int:
        return self.stage1_steps + self.stage2_total

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class TrainingConfig:
    """The sections that determine trained parameters (given the demonstrations): what
    :func:`recapa_jax.train.loop.train` consumes and what a checkpoint is checked against."""

    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()

    def replace(self, **changes) -> TrainingConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def paper_train_config() -> TrainConfig:
    """Appendix A: AdamW lr 1e-4, weight decay 0.01, batch 32, cosine schedule with 1,000
    linear warm-up steps, 200k steps in total (20k stage 1 + 180k stage 2)."""
    return TrainConfig(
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
    )
