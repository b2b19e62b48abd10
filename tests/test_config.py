"""The experiment config tree: presets, the one override syntax (every section), the
order preset -> overrides -> variant -> overrides -> derived sizes, JSON round trip, and
errors that name the bad override before any work starts."""

import dataclasses

import pytest

from recapa_jax import variants
from recapa_jax.cli import overrides_from_args
from recapa_jax.config import (
    DERIVED_FIELDS,
    ConfigError,
    ExperimentConfig,
    apply_overrides,
    build_config,
    default_preset,
    preset,
)


def test_presets_are_defined_once_and_differ_where_they_should():
    d, p, t = preset("default"), preset("paper"), preset("tiny")
    assert (d.data.demos, d.train.stage2_steps, d.model.subgoal_window) == (1280, 1200, 6)
    assert d.train.boundary_weight == 3.0 and d.eval.episodes == 64
    assert (p.data.demos, p.train.total_steps, p.env.max_horizon) == (20_000, 200_000, 12)
    assert (t.data.demos, t.train.stage1_steps, t.eval.episodes) == (16, 4, 8)
    assert {d.preset, p.preset, t.preset} == {"default", "paper", "tiny"}
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        preset("huge")


def test_overrides_reach_every_section():
    cfg = apply_overrides(
        default_preset(),
        [
            "model.d_model=128",
            "loss.sigmas=0.05,0.1",
            "loss.use_score=false",
            "train.frozen=trajectory,text",
            'train.stage2_phases=[[10, ["action"]], [5, []]]',
            "env.num_objects=5",
            "data.demos=100",
            "correction.top_k=3",
            "eval.inject_prob=0.1",
            "ppo.num_envs=16",
        ],
    )
    assert cfg.model.d_model == 128 and cfg.loss.sigmas == (0.05, 0.1)
    assert cfg.loss.use_score is False and cfg.train.frozen == ("trajectory", "text")
    assert cfg.train.stage2_phases == ((10, ("action",)), (5, ()))
    assert (cfg.env.num_objects, cfg.data.demos, cfg.correction.top_k) == (5, 100, 3)
    assert (cfg.eval.inject_prob, cfg.ppo.num_envs) == (0.1, 16)
    assert ExperimentConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    "bad, match",
    [
        ("model.width=3", "ModelConfig has no field 'width'"),
        ("d_model=3", "section.field=value"),
        ("optim.lr=1", "unknown section 'optim'"),
        ("loss.use_score=maybe", "expected a boolean"),
        ("train.stage2_steps=abc", r"'train.stage2_steps=abc'.*expected an integer"),
        ("correction.top_k=0", r"'correction.top_k=0'.*top_k must be >= 1"),
        ("eval.resamples=-5", r"'eval.resamples=-5'.*resamples must be >= 0"),
        ("data.demos=2", r"data.demos must be >= 4"),
        ("model.obs_dim=7", "derived from the task suite"),
    ],
)
def test_bad_overrides_name_the_override(bad, match):
    with pytest.raises(ConfigError, match=match):
        apply_overrides(default_preset(), [bad])


def test_overrides_are_validated_together_in_either_order():
    windows = ["model.action_window=12", "model.subgoal_window=16", "model.trajectory_window=24"]
    for order in (windows, windows[::-1]):
        cfg = build_config("default", order)
        assert (cfg.model.action_window, cfg.model.subgoal_window) == (12, 16)
        assert cfg.model.trajectory_window == 24
    # the checks still run on the values after every override: one line naming them
    with pytest.raises(ConfigError, match=r"'model.action_window=12', 'model.subgoal_window=8'"):
        apply_overrides(default_preset(), ["model.action_window=12", "model.subgoal_window=8"])


def test_order_preset_overrides_variant_overrides():
    # the variant sees the user's stage-2 steps (Separate-* splits them) ...
    cfg = build_config("tiny", ["train.stage2_steps=9"], variant="separate_bottomup")
    assert sum(n for n, _ in cfg.train.stage2_phases) == 9
    # ... and a user override wins over the variant
    cfg = build_config("tiny", ["loss.alignment=kl"], variant="wo_alignment")
    assert cfg.loss.alignment == "kl" and cfg.loss.use_score is False
    cfg = build_config("tiny", ["correction.use_action_tier=true"], variant="only_pred")
    assert cfg.correction.use_action_tier and not cfg.correction.use_trajectory_tier
    assert cfg.variant == "only_pred" and cfg.preset == "tiny"


def test_build_config_derives_the_model_sizes_and_seeds():
    cfg = build_config("tiny", seed=3)
    base = preset("tiny")
    for f in DERIVED_FIELDS:
        section, name = f.split(".")
        assert name == "entity_view" or getattr(cfg.model, name) > 0
    assert cfg.model.entity_view == ()  # the tiny preset has no object view
    assert build_config("default").model.entity_view == (8, 9)
    assert (
        cfg.model.obs_dim != base.model.obs_dim or cfg.model.num_actions != base.model.num_actions
    )
    assert cfg.seed == 3 and cfg.train.seed == 3
    with pytest.raises(ConfigError, match="seed"):
        build_config("tiny", seed=-1)
    with pytest.raises(ConfigError, match="unknown variant"):
        build_config("tiny", variant="nope")


def test_cli_shorthands_come_before_set():
    ns = type("A", (), {})()
    ns.demos, ns.eval_episodes, ns.min_horizon, ns.max_horizon = 64, None, None, 2
    ns.num_objects, ns.inject_prob, ns.resamples = None, 0.25, None
    ns.correction, ns.set = ["top_k=2"], ["data.demos=32"]
    over = overrides_from_args(ns)
    assert over == [
        "data.demos=64",
        "env.max_horizon=2",
        "eval.inject_prob=0.25",
        "correction.top_k=2",
        "data.demos=32",
    ]
    assert apply_overrides(default_preset(), over).data.demos == 32


def test_configs_are_frozen_and_hashable():
    cfg = default_preset()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1
    assert hash(cfg.correction) == hash(dataclasses.replace(cfg.correction))
    assert variants.get("full").apply(cfg).training() == cfg.training()
