"""The experiment configuration: one frozen tree, the presets, one override syntax.

An :class:`ExperimentConfig` holds everything that determines a run, in sections
(``model``, ``loss``, ``train``, ``env``: the suite's *training* tasks, ``data``,
``correction``, ``eval``, ``ppo``) plus ``suite``, ``preset``, ``variant`` (names, for the
record) and ``seed`` (demonstrations and evaluation tasks; also ``train.seed``).

A run's config (:func:`build_config`), in this order:

1. the preset (:data:`PRESETS`; ``paper`` takes its model and optimiser, Appendix A, from
   :func:`~recapa_jax.models.config.paper_model_config` and
   :func:`~recapa_jax.train.config.paper_train_config`);
2. the user's ``section.field=value`` overrides (:func:`apply_overrides`, validated once
   all are applied), so that an ablation variant sees them;
3. the ablation variant (:mod:`recapa_jax.variants`);
4. the user's overrides again, so that a user override always wins;
5. the suite's data-dependent sizes (:data:`DERIVED_FIELDS`), derived, never set.

A bad value is a :class:`ConfigError` naming the override, before any work starts."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from recapa_jax import suites, variants
from recapa_jax.baselines.ppo import PPOConfig
from recapa_jax.envs.babyai.config import BabyAIConfig
from recapa_jax.envs.config import EnvConfig
from recapa_jax.inference.correction import CorrectionConfig
from recapa_jax.losses.total import LossConfig
from recapa_jax.models.config import ModelConfig, paper_model_config
from recapa_jax.suites.regimes import REGIMES
from recapa_jax.train.config import TrainConfig, TrainingConfig, paper_train_config

SUITES = ("household", "babyai")
# the env section's type per suite
ENV_CONFIGS = {"household": EnvConfig, "babyai": BabyAIConfig}
# Fields the suite derives from its environment (step 5 above); an override is an error.
DERIVED_FIELDS = tuple(
    f"model.{f}" for f in ("obs_dim", "num_actions", "vocab_size", "max_text_len", "entity_view")
)


class ConfigError(ValueError):
    """A bad preset, override, variant or field value (raised before any work starts)."""


def _require(section: str, obj, name: str, ok: Callable, expected: str) -> None:
    """``ValueError("<section>.<name> must be <expected>, got <value>")`` unless ``ok(value)``."""
    value = getattr(obj, name)
    if not ok(value):
        raise ValueError(f"{section}.{name} must be {expected}, got {value!r}")


@dataclass(frozen=True)
class DataConfig:
    """Expert demonstrations: how many, generated how many at once, and the held-out
    split for the offline accuracies (the last :attr:`num_held_out` episodes)."""

    demos: int = 1280
    chunk: int = 64
    held_out_every: int = 10
    min_held_out: int = 2
    # expert episodes for fitting the correction's numbers: separate draws (reset keys
    # fold_in(PRNGKey(calibration_key_base + seed), i)), disjoint from training and
    # evaluation tasks
    calibration: int = 128
    calibration_key_base: int = 20_000

    def __post_init__(self):
        _require("data", self, "demos", lambda v: v >= 4, ">= 4")
        _require("data", self, "chunk", lambda v: v >= 1, ">= 1")
        if self.held_out_every < 2 or self.min_held_out < 1:
            raise ValueError(
                f"data.held_out_every must be >= 2 and data.min_held_out >= 1, got "
                f"{self.held_out_every} and {self.min_held_out}"
            )
        _require("data", self, "calibration", lambda v: v >= 0, ">= 0")
        if self.num_held_out >= self.demos:
            raise ValueError(
                f"data.demos={self.demos} leaves no training episode after holding out "
                f"{self.num_held_out}"
            )

    @property
    def num_held_out(self) -> int:
        return max(self.min_held_out, self.demos // self.held_out_every)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation rollouts: ``episodes`` tasks per run (the same for every run and
    variant of a seed), their prompt ``templates``, the bootstrap resamples of the CIs,
    and whether each correction tier is also evaluated alone (``per_tier``).

    ``regimes`` are the conditions every run is evaluated under, on the same tasks:

    - ``clean``: the suite as it is (plus the base perturbation ``inject_prob`` /
      ``inject_step`` of every regime, off by default);
    - ``injection``: a wrong action injected with probability ``injection_prob`` per
      step (the oracle labels it; what follows shows whether errors cascade);
    - ``markers``: degraded completion markers (the paper's premise, an imperfect
      planner): each marker dropped with probability ``markers_drop`` or delayed by
      ``markers_delay_steps`` steps with probability ``markers_delay``;
    - ``no_markers``: no completion marker at all (the agent sees the prompt and the
      planner's subgoal list; only the subgoal tier can tell that a subgoal is done);
    - ``low_data``: a model trained on ``low_data_fraction`` of the training
      demonstrations (and calibrated on the same calibration split), evaluated clean;
    - ``slip``: exactly one wrong, state-changing action per episode, forced at a step
      drawn from 1..``slip_window`` (or the first later step where one exists): the
      results report recovery, success and EPR conditional on the slip.
    """

    episodes: int = 64
    templates: str = "all"
    inject_prob: float = 0.0
    inject_step: int = -1
    resamples: int = 1000
    per_tier: bool = False
    key_base: int = 10_000
    regimes: tuple[str, ...] = ("clean",)
    injection_prob: float = 0.1
    markers_drop: float = 0.25
    markers_delay: float = 0.25
    markers_delay_steps: int = 4
    low_data_fraction: float = 0.1
    slip_window: int = 8

    def __post_init__(self):
        object.__setattr__(self, "regimes", tuple(self.regimes))
        _require(
            "eval",
            self,
            "regimes",
            lambda v: v and set(v) <= set(REGIMES) and len(set(v)) == len(v),
            f"distinct names from {REGIMES}",
        )
        for name in ("injection_prob", "markers_drop", "markers_delay"):
            _require("eval", self, name, lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
        if self.markers_drop + self.markers_delay > 1.0:
            raise ValueError("eval.markers_drop + eval.markers_delay must be <= 1")
        _require("eval", self, "low_data_fraction", lambda v: 0.0 < v < 1.0, "in (0, 1)")
        _require("eval", self, "episodes", lambda v: v >= 2, ">= 2")
        templates = ("train", "eval", "all")
        _require("eval", self, "templates", lambda v: v in templates, "'train', 'eval' or 'all'")
        _require("eval", self, "inject_prob", lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
        _require("eval", self, "inject_step", lambda v: v >= -1, ">= -1 (-1 = never)")
        _require("eval", self, "markers_delay_steps", lambda v: v >= 0, ">= 0")
        _require("eval", self, "slip_window", lambda v: v >= 1, ">= 1")
        _require("eval", self, "resamples", lambda v: v >= 0, ">= 0 (0 = no CIs)")


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that determines a run (see the module docstring for the sections)."""

    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    env: EnvConfig | BabyAIConfig = EnvConfig()
    data: DataConfig = DataConfig()
    correction: CorrectionConfig = CorrectionConfig()
    eval: EvalConfig = EvalConfig()
    ppo: PPOConfig = PPOConfig()
    suite: str = "household"
    preset: str = "default"
    variant: str = "full"
    seed: int = 0

    def __post_init__(self):
        if self.suite not in SUITES:
            raise ValueError(f"unknown suite {self.suite!r}; expected one of {SUITES}")
        if not isinstance(self.env, ENV_CONFIGS[self.suite]):
            raise ValueError(
                f"suite {self.suite!r} needs an env section of type "
                f"{ENV_CONFIGS[self.suite].__name__}, got {type(self.env).__name__}"
            )
        forward = self.correction.action_score == "forward"
        if (forward or self.train.forward_tasks) and not (
            self.model.forward_head and self.train.forward_tasks
        ):
            raise ValueError(
                "the forward scores need model.forward_head=true and train.forward_tasks > 0 "
                "(the variant 'forward_scores' sets them with correction.action_score=forward)"
            )

    def replace(self, **changes) -> ExperimentConfig:
        return dataclasses.replace(self, **changes)

    def training(self) -> TrainingConfig:
        """The sections that determine the trained parameters (model, loss, train)."""
        return TrainingConfig(model=self.model, loss=self.loss, train=self.train)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> ExperimentConfig:
        """Inverse of :meth:`to_dict` (tuples restored from JSON lists)."""
        return _from_json(cls, d, env=ENV_CONFIGS[d.get("suite", "household")])


# ---- presets ------------------------------------------------------------------------------
def default_preset() -> ExperimentConfig:
    """The CPU preset (about 10 minutes on 2 cores): the library's small model with the
    policy's subgoal look-up in the scene by object type (keyed by the type alone),
    subgoal-start anchors drawn 4x as often."""
    return ExperimentConfig(
        model=ModelConfig(subgoal_window=6, goal_readout=True, goal_readout_keys="identity"),
        train=TrainConfig(stage2_steps=1200, boundary_weight=3.0),
        env=EnvConfig(max_horizon=3, object_view=True),
    )


def paper_preset() -> ExperimentConfig:
    """The paper's optimiser and a bigger model (meant for a GPU)."""
    return ExperimentConfig(
        model=paper_model_config(goal_readout=True, goal_readout_keys="identity"),
        train=paper_train_config(),
        env=EnvConfig(max_horizon=12, num_objects=6, object_view=True),
        data=DataConfig(demos=20_000, chunk=2048),
        eval=EvalConfig(episodes=4096),
        preset="paper",
    )


# the end-to-end tests' training: seconds of compute after compilation
_TINY_TRAIN = TrainConfig(stage1_steps=4, stage2_steps=8, batch_size=8, log_every=4)


def tiny_preset() -> ExperimentConfig:
    """The end-to-end test's configuration (seconds of compute after compilation)."""
    return ExperimentConfig(
        train=_TINY_TRAIN,
        env=EnvConfig(max_horizon=2, num_objects=3),
        data=DataConfig(demos=16, chunk=16),
        eval=EvalConfig(episodes=8),
        preset="tiny",
    )


def babyai_preset() -> ExperimentConfig:
    """BabyAI on the CPU (``experiments.train_babyai``, <= 20 minutes on 2 cores with the
    demonstrations; the bot needs more than the 128-step cap on 15% of GoToSeq's seeds:
    those are dropped). Sized from measurements (``recapa_jax/envs/babyai/README.md``);
    the figures of docs/babyai.md are this."""
    return ExperimentConfig(
        model=ModelConfig(obs_encoder="babyai_grid", subgoal_window=8, trajectory_window=16),
        train=TrainConfig(batch_size=16, stage2_steps=600, boundary_weight=3.0),
        env=BabyAIConfig(max_steps=128),
        data=DataConfig(demos=1000),
        correction=CorrectionConfig(top_k=3),
        # the bot's episodes are several times the household's: the slip within 32 steps
        eval=EvalConfig(episodes=256, slip_window=32),
        suite="babyai",
        preset="babyai",
    )


def babyai_memory_preset() -> ExperimentConfig:
    """The BabyAI baselines' kind of agent on the CPU (exploratory, see docs/babyai.md:
    chosen on GoToSeq seed 5 only): the level's own step limit, BabyAI 1.1's FiLM
    encoder, an LSTM over the whole episode, behaviour cloning on every step of packed
    episodes, 20 epochs validated about once an epoch (GoToSeq: 107 steps) with early
    stopping."""
    base = babyai_preset()
    return base.replace(
        model=dataclasses.replace(
            base.model,
            grid_encoder="film",
            grid_channels=16,
            step_features="shared",
            memory="lstm",
            window_attention="causal",
            goal_readout=True,
        ),
        train=dataclasses.replace(
            base.train,
            # 2 rows a step, not 8: four times the updates for the same epochs (GoToSeq
            # seed 0: success 0.070 -> 0.312, docs/babyai.md)
            sequence_rows=2,
            stage2_epochs=20.0,
            val_fraction=0.1,
            val_every=104,
            patience=4,
        ),
        env=dataclasses.replace(base.env, max_steps=0),
        preset="babyai_memory",
    )


def babyai_10k_preset() -> ExperimentConfig:
    """``babyai_memory`` at 10,000 demonstrations (cached on disk) and 8 packed rows a
    step, validated about once an epoch: 20 epochs in about 5,300 steps (2 rows would
    take 21,000). GoToSeq seeds 0-2: 0.758 / 0.773 / 0.742, SynthSeq and BossLevel seed 0:
    0.461 and 0.430, about 12 min each on an H100 host (docs/babyai.md); on 2 cores the
    bot alone takes about 12 min."""
    base = babyai_memory_preset()
    return base.replace(
        data=dataclasses.replace(base.data, demos=10_000, chunk=512),
        train=dataclasses.replace(base.train, sequence_rows=8, val_every=260),
        preset="babyai_10k",
    )


def babyai_gpu_preset() -> ExperimentConfig:
    """BabyAI at 10x the CPU preset's demonstrations and the library's windows, meant
    for a GPU host. Not measured yet."""
    base = babyai_preset()
    return base.replace(
        model=dataclasses.replace(base.model, subgoal_window=12, trajectory_window=32),
        data=dataclasses.replace(base.data, demos=10 * base.data.demos, chunk=512),
        train=dataclasses.replace(base.train, batch_size=32, stage2_steps=12_000),
        env=dataclasses.replace(base.env, max_steps=256, num_workers=8),
        correction=dataclasses.replace(base.correction, top_k=5),
        eval=dataclasses.replace(base.eval, episodes=1024),
        preset="babyai_gpu",
    )


def babyai_tiny_preset() -> ExperimentConfig:
    """BabyAI's end-to-end test configuration (the CPU preset's model)."""
    base = babyai_preset()
    return base.replace(
        train=_TINY_TRAIN,
        env=BabyAIConfig(level="BabyAI-GoToSeq-v0", max_steps=64),
        data=DataConfig(demos=16, chunk=16, calibration=16),
        eval=EvalConfig(episodes=8),
        preset="babyai_tiny",
    )


# name -> its function ``<name>_preset``
PRESETS: dict[str, Callable[[], ExperimentConfig]] = {
    f.__name__.removesuffix("_preset"): f
    for f in (default_preset, paper_preset, tiny_preset, babyai_preset, babyai_memory_preset)
    + (babyai_10k_preset, babyai_gpu_preset, babyai_tiny_preset)
}


def preset(name: str) -> ExperimentConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]()


# ---- overrides ----------------------------------------------------------------------------
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def _parse(text: str, typ, what: str):
    """Parse ``text`` as a value of type ``typ`` (int, float, bool, str, tuples)."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if text.lower() in ("none", "null") and len(args) < len(typing.get_args(typ)):
            return None
        return _parse(text, args[0], what)
    if origin is tuple:
        inner = typing.get_args(typ)[0]
        if typing.get_origin(inner) is tuple:  # nested tuples (stage2_phases): JSON
            try:
                value = json.loads(text)
            except json.JSONDecodeError as err:
                raise ConfigError(f'{what}: expected a JSON list, e.g. [[100, ["text"]]]') from err
            return _from_json(typ, value)
        items = [t.strip() for t in text.split(",") if t.strip() != ""]
        return tuple(_parse(t, inner, what) for t in items)
    if typ is bool:
        if text.lower() not in _TRUE + _FALSE:
            raise ConfigError(f"{what}: expected a boolean (true/false), got {text!r}")
        return text.lower() in _TRUE
    if typ in (int, float):
        try:
            return typ(text)
        except ValueError:
            kind = "an integer" if typ is int else "a number"
            raise ConfigError(f"{what}: expected {kind}, got {text!r}") from None
    if typ is str:
        return text
    raise ConfigError(f"{what}: fields of type {typ} cannot be overridden from text")


def _from_json(typ, value, **field_types):
    """A JSON value -> ``typ`` (dataclasses by field, ``field_types`` first; tuples from lists)."""
    if dataclasses.is_dataclass(typ):
        hints = typing.get_type_hints(typ) | field_types
        names = {f.name for f in dataclasses.fields(typ) if f.init}
        return typ(**{k: _from_json(hints[k], v) for k, v in value.items() if k in names})
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        return _from_json(args[0], value)
    if origin is tuple:
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(args[0], v) for v in value)
        return tuple(_from_json(a, v) for a, v in zip(args, value, strict=True))
    return value


def _parse_override(item: str, sections: dict, allow_derived: bool) -> tuple[str, str, object]:
    """``"section.field=value"`` -> (section, field, parsed value). Raises ConfigError."""
    if "=" not in item or "." not in item.split("=", 1)[0]:
        raise ConfigError(f"override {item!r} must look like section.field=value")
    key, text = item.split("=", 1)
    section, field = (s.strip() for s in key.split(".", 1))
    if section not in sections:
        raise ConfigError(
            f"override {item!r}: unknown section {section!r}; expected one of {', '.join(sections)}"
        )
    obj = sections[section]
    fields = sorted(f.name for f in dataclasses.fields(obj) if f.init)
    if field not in fields:
        raise ConfigError(
            f"override {item!r}: {type(obj).__name__} has no field {field!r}; "
            f"fields: {', '.join(fields)}"
        )
    if not allow_derived and f"{section}.{field}" in DERIVED_FIELDS:
        raise ConfigError(
            f"override {item!r}: {section}.{field} is derived from the task suite and cannot be set"
        )
    ftype = typing.get_type_hints(type(obj))[field]
    return section, field, _parse(text.strip(), ftype, f"override {item!r}")


def apply_overrides(cfg, overrides: Sequence[str], *, allow_derived: bool = False):
    """Apply ``["model.d_model=128", "correction.top_k=3", ...]`` to a dataclass of
    dataclass sections (an :class:`ExperimentConfig` or a ``TrainingConfig``); later
    items win. Raises :class:`ConfigError` naming the override (unknown section or field,
    a value of the wrong type or rejected by its section, a derived field)."""
    sections = {
        f.name: getattr(cfg, f.name)
        for f in dataclasses.fields(cfg)
        if dataclasses.is_dataclass(getattr(cfg, f.name))
    }
    changes: dict[str, dict] = {}  # section -> {field: value}, later items win
    items: dict[str, list[str]] = {}  # section -> its overrides (for the error)
    for item in overrides:
        section, field, value = _parse_override(item, sections, allow_derived)
        changes.setdefault(section, {})[field] = value
        items.setdefault(section, []).append(item)
    # validated once, after every override is applied (a section's checks see all of them)
    for section, change in changes.items():
        try:
            sections[section] = dataclasses.replace(sections[section], **change)
        except (ValueError, TypeError) as err:
            named = ", ".join(map(repr, items[section]))
            raise ConfigError(f"override{'s' * (len(items[section]) > 1)} {named}: {err}") from None
    try:
        return dataclasses.replace(cfg, **sections)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"overrides {list(overrides)}: {err}") from None


# ---- putting it together ------------------------------------------------------------------
def with_seed(cfg: ExperimentConfig, seed: int) -> ExperimentConfig:
    """The run's seed: demonstrations, evaluation tasks and (as ``train.seed``) training."""
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    return cfg.replace(seed=seed, train=dataclasses.replace(cfg.train, seed=seed))


def training_preset(preset_name: str, overrides: Sequence[str] = ()) -> TrainingConfig:
    """The model, loss and train sections of a preset with overrides (the model's
    data-dependent sizes may be overridden here: for synthetic data and benchmarks)."""
    return apply_overrides(preset(preset_name), list(overrides), allow_derived=True).training()


def build_config(
    preset_name: str = "default",
    overrides: Sequence[str] = (),
    variant: str = "full",
    seed: int = 0,
) -> ExperimentConfig:
    """A run's config (see the module docstring). Raises :class:`ConfigError`."""
    cfg = with_seed(preset(preset_name), seed)
    cfg = apply_overrides(cfg, overrides)
    try:
        cfg = variants.get(variant).apply(cfg)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    cfg = apply_overrides(cfg, overrides)
    return suites.get(cfg.suite).resolve(cfg)
