"""NaN/Inf guard, compile-once (chex), configs and presets, variants, the optimiser's
frozen groups and schedule, phases."""

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from train_helpers import default_cfg

from recapa_jax.models import Recapa
from recapa_jax.train import (
    VARIANTS,
    ExperimentConfig,
    MetricLogger,
    NonFiniteLossError,
    TrainConfig,
    apply_overrides,
    build_phases,
    get_config,
    make_optimizer,
    make_sample_fn,
    make_train_step,
    train,
    variant,
)
from recapa_jax.train.optim import lr_schedule, resolve_frozen, stage_frozen
from recapa_jax.train.sharding import check_divisible, make_mesh, replicated
from recapa_jax.train.state import run_keys

# ---- NaN / Inf guard --------------------------------------------------------------------


def test_logger_names_step_and_term():
    log = MetricLogger(None, 10, progress=False)
    for s in range(5):
        bad = float("nan") if s == 3 else 1.0
        log.record(
            s, {"loss": jnp.float32(bad), "score_action": jnp.float32(bad), "bc": jnp.float32(1.0)}
        )
    with pytest.raises(NonFiniteLossError, match="step 3: term 'score_action' = nan") as err:
        log.flush()
    assert err.value.step == 3 and err.value.term == "score_action"
    assert [s for s, _ in log.history] == [0, 1, 2]
    log.record(9, {"loss": jnp.float32(math.inf)})
    with pytest.raises(NonFiniteLossError, match="step 9: term 'loss' = inf"):
        log.flush()


@pytest.mark.slow
def test_run_stops_on_a_nan_loss(default_run, synthetic):
    # Observations at the edge of float32 overflow inside the encoders (same compiled
    # program as the default run: only the data differ).
    eps = synthetic["train"]
    huge = dataclasses.replace(eps, obs=jnp.where(eps.valid[..., None], 3e38, eps.obs))
    with pytest.raises(NonFiniteLossError, match=r"step 0: term 'contrast_\w+'"):
        train(default_cfg("train.log_every=1"), huge, neg_fn=synthetic["neg_fn"])


# ---- compile once -------------------------------------------------------------------------


@pytest.mark.slow
def test_train_step_compiles_once_chex(default_run, synthetic):
    result, _ = default_run
    cfg = default_cfg()
    mesh = make_mesh()
    rep = replicated(mesh)
    state = jax.jit(lambda s: jax.tree.map(jnp.copy, s), out_shardings=rep)(result.state)
    phase = build_phases(cfg.train)[1]
    params = state.params
    opt = make_optimizer(cfg.train, phase.steps, stage_frozen(2, phase.frozen, params), params)
    chex.clear_trace_counter()
    step = make_train_step(Recapa(cfg.model), cfg.loss, opt, 2, mesh, chex_max_traces=1)
    sample = make_sample_fn(
        cfg.model,
        cfg.train.batch_size,
        cfg.train.num_negatives,
        synthetic["neg_fn"],
        run_keys(cfg.train.seed)["data"],
        False,
        mesh,
    )
    episodes = jax.device_put(synthetic["train"], rep)
    for _ in range(3):
        batch = sample(episodes, state.step)
        state, metrics = step(state, batch)
    assert np.isfinite(float(metrics["loss"])) and step.trace_count() == 1
    half = jax.tree.map(lambda x: x[: cfg.train.batch_size // 2], batch)
    with pytest.raises(AssertionError, match="traced > 1 times"):
        step(state, half)
    chex.clear_trace_counter()


# ---- configs ------------------------------------------------------------------------------


def test_paper_preset():
    cfg = get_config("paper")
    t = cfg.train
    assert (t.learning_rate, t.weight_decay, t.batch_size, t.warmup_steps) == (1e-4, 0.01, 32, 1000)
    assert t.total_steps == 200_000
    assert cfg.model.d_model > get_config("default").model.d_model
    assert (cfg.loss.lambda_pred, cfg.loss.lambda_score, cfg.loss.lambda_sinkhorn) == (
        0.5,
        0.2,
        0.1,
    )
    sched = lr_schedule(t, t.stage2_steps)
    assert float(sched(0)) == 0.0 and math.isclose(float(sched(1000)), 1e-4, rel_tol=1e-6)
    assert float(sched(t.stage2_steps)) < 1e-9


def test_overrides():
    cfg = apply_overrides(
        get_config(),
        [
            "model.d_model=128",
            "loss.sigmas=0.05,0.1",
            "loss.use_score=false",
            "train.frozen=trajectory,text",
            'train.stage2_phases=[[10, ["action"]], [5, []]]',
            "loss.alignment=kl",
        ],
    )
    assert cfg.model.d_model == 128 and cfg.loss.sigmas == (0.05, 0.1)
    assert cfg.loss.use_score is False and cfg.loss.alignment == "kl"
    assert cfg.train.frozen == ("trajectory", "text")
    assert cfg.train.stage2_phases == ((10, ("action",)), (5, ()))
    assert ExperimentConfig.from_dict(cfg.to_dict()) == cfg
    for bad, match in [
        ("model.width=3", "no field 'width'"),
        ("d_model=3", "section.field"),
        ("optim.lr=1", "unknown section"),
        ("loss.use_score=maybe", "boolean"),
    ]:
        with pytest.raises(ValueError, match=match):
            apply_overrides(get_config(), [bad])
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("huge")


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_variant_is_a_valid_config(name):
    cfg = variant(get_config(), name)
    assert cfg.variant == name
    m, lo, tr = cfg.model, cfg.loss, cfg.train
    if lo.alignment != "none":
        assert m.use_trajectory_level
    if name == "flat_head":
        assert m.flat_head and m.action_window_len == m.trajectory_window
    if name == "separate_parallel":
        assert m.stop_gradient_between_levels
    if name == "frozen_traj_level":
        assert "trajectory" in tr.frozen
    if name == "kl_score_field":
        assert lo.alignment == "kl" and lo.use_score
    if name in ("wo_pred", "only_refl", "wo_pred_and_refl"):
        assert not lo.use_prediction
    if name.startswith("separate_") and name != "separate_parallel":
        phases = build_phases(tr)
        assert [p.stage for p in phases] == [1, 2, 2, 2]
        trained = [({"action", "subgoal", "trajectory"} - set(p.frozen)) for p in phases[1:]]
        order = [{"action"}, {"subgoal"}, {"trajectory"}]
        assert trained == (order if name == "separate_bottomup" else order[::-1])
        assert sum(p.steps for p in phases[1:]) == get_config().train.stage2_steps


def test_train_config_validation():
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="> 0"):
        TrainConfig(stage1_steps=0, stage2_steps=0)
    with pytest.raises(ValueError, match="not divisible"):
        check_divisible(30, jax.sharding.Mesh(np.array(jax.devices() * 4)[:4], ("data",)))


# ---- optimiser -----------------------------------------------------------------------------


def _fake_params():
    names = ("text_encoder", "action_encoder", "trajectory_encoder", "score_action")
    return {"params": {n: {"w": jnp.ones((3,)), "b": {"c": jnp.ones((2,))}} for n in names}}


def test_frozen_groups_get_exactly_zero_updates():
    params = _fake_params()
    frozen = resolve_frozen(("trajectory", "score_action"), params)
    assert frozen == ("score_action", "trajectory_encoder")
    opt = make_optimizer(TrainConfig(warmup_steps=0, weight_decay=0.5), 10, frozen, params)
    state = opt.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    for _ in range(3):
        updates, state = opt.update(grads, state, params)
        params = optax.apply_updates(params, updates)
    for name, sub in params["params"].items():
        moved = any(float(jnp.abs(x - 1).max()) > 0 for x in jax.tree.leaves(sub))
        assert moved == (name not in frozen), name


def test_stage1_trains_only_the_window_encoders():
    params = _fake_params()
    assert stage_frozen(1, (), params) == ("score_action", "text_encoder")
    with pytest.raises(ValueError, match="cannot freeze 'decoder'"):
        resolve_frozen(("decoder",), params)


def test_schedule_warmup_then_cosine():
    tc = TrainConfig(learning_rate=1e-3, warmup_steps=10)
    s = lr_schedule(tc, 110)
    assert float(s(0)) == 0.0 and math.isclose(float(s(5)), 5e-4, rel_tol=1e-5)
    assert math.isclose(float(s(10)), 1e-3, rel_tol=1e-5)
    assert math.isclose(float(s(60)), 5e-4, rel_tol=1e-3) and float(s(110)) < 1e-9
