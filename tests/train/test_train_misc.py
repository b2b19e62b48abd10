"""NaN/Inf guard, compile-once (chex), the paper's train config, the optimiser's frozen
groups and schedule, phases. (Experiment configs, overrides and variants:
tests/test_config.py.)"""

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from train_helpers import default_cfg

from recapa_jax.config import paper_preset
from recapa_jax.models import ModelConfig, Recapa
from recapa_jax.train import (
    MetricLogger,
    NonFiniteLossError,
    TrainConfig,
    build_phases,
    make_optimizer,
    make_sample_fn,
    make_train_step,
    train,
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
    cfg = paper_preset()
    t = cfg.train
    assert (t.learning_rate, t.weight_decay, t.batch_size, t.warmup_steps) == (1e-4, 0.01, 32, 1000)
    assert t.total_steps == 200_000
    assert cfg.model.d_model == 256 and cfg.model.d_model > ModelConfig().d_model
    assert (cfg.loss.lambda_pred, cfg.loss.lambda_score, cfg.loss.lambda_sinkhorn) == (
        0.5,
        0.2,
        0.1,
    )
    sched = lr_schedule(t, t.stage2_steps)
    assert float(sched(0)) == 0.0 and math.isclose(float(sched(1000)), 1e-4, rel_tol=1e-6)
    assert float(sched(t.stage2_steps)) < 1e-9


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
