"""The composed model: module tree per ablation variant, the window alignment of the
action head (it never sees a_t), masking, leading dims and the inference functions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax import variants
from recapa_jax.config import ExperimentConfig
from recapa_jax.data.synthetic import (
    SyntheticConfig,
    make_synthetic_episodes,
    model_config_for,
    simple_hard_negatives,
)
from recapa_jax.data.windows import make_batch
from recapa_jax.models import (
    ModelConfig,
    Recapa,
    action_logits,
    init_params,
    predict_subgoal,
    prompt_tokens,
    subgoal_representation,
    subgoal_text_embeddings,
    trajectory_tokens,
)
from recapa_jax.models.text_encoder import BagTextEncoder
from recapa_jax.models.types import Window

TINY = ModelConfig(
    d_model=16,
    num_heads=2,
    head_hidden=32,
    score_hidden=32,
    action_window=3,
    subgoal_window=6,
    subgoal_stride=2,
    trajectory_window=12,
)
SC = SyntheticConfig()
CFG = model_config_for(SC, TINY)


@pytest.fixture(scope="module")
def setup():
    episodes = make_synthetic_episodes(16, SC, seed=3)
    batch = jax.jit(
        lambda e: make_batch(
            jax.random.PRNGKey(1), e, CFG, 8, 2, simple_hard_negatives(SC.num_actions)
        )
    )(episodes)
    params = jax.jit(lambda: init_params(jax.random.PRNGKey(0), CFG))()
    return params, batch


def _garbage(w: Window, key) -> Window:
    """Random obs / actions at the invalid (padding) positions only."""
    k1, k2 = jax.random.split(key)
    inv = ~w.valid
    obs = jnp.where(inv[..., None], jax.random.normal(k1, w.obs.shape) * 5, w.obs)
    act = jnp.where(inv, jax.random.randint(k2, w.actions.shape, 0, CFG.num_actions), w.actions)
    return Window(obs, act, w.valid)


@pytest.fixture(scope="module")
def probe(setup):
    params, batch = setup
    a, s, t = batch.action, batch.subgoal, batch.trajectory
    cand = jnp.array([[0, 1, 2]] * batch.batch_size, jnp.int32)
    pt = batch.prompt_tokens
    st = batch.subgoal_tokens[jnp.arange(batch.batch_size), batch.subgoal_index]
    st_other = batch.subgoal_tokens[jnp.arange(batch.batch_size), 0].at[:, 0].add(1)

    def logits_of(params, w, p=pt, g=st):
        return action_logits(params, CFG, w, p, g)

    @jax.jit
    def run(params):
        other_last = a.replace(actions=a.actions.at[:, -1].set((a.actions[:, -1] + 1) % 8))
        other_prev = a.replace(actions=a.actions.at[:, -2].set((a.actions[:, -2] + 3) % 8))
        other_obs = a.replace(obs=a.obs.at[:, -1, 0].add(1.0))
        key = jax.random.PRNGKey(5)
        one = jax.tree.map(lambda x: x[0], a)
        return {
            "logits": logits_of(params, a),
            "logits_last": logits_of(params, other_last),
            "logits_prev": logits_of(params, other_prev),
            "logits_obs": logits_of(params, other_obs),
            "logits_task": logits_of(params, a, g=st_other),
            "logits_pad": logits_of(params, _garbage(a, key)),
            "logits_one": logits_of(params, one, pt[0], st[0]),
            "logits_vmap": jax.vmap(lambda w, p, g: action_logits(params, CFG, w, p, g))(a, pt, st),
            "z_hat": predict_subgoal(params, CFG, a, cand),
            "z_hat_one": predict_subgoal(params, CFG, one, cand[0]),
            "text": subgoal_text_embeddings(params, CFG, batch.subgoal_tokens),
            "z_s": subgoal_representation(params, CFG, s),
            "z_s_pad": subgoal_representation(params, CFG, _garbage(s, key)),
            "traj": trajectory_tokens(params, CFG, t),
            "traj_pad": trajectory_tokens(params, CFG, _garbage(t, key)),
            "prompt": prompt_tokens(params, CFG, batch.prompt_tokens),
        }

    return jax.device_get(run(params)), batch


def test_action_head_does_not_see_the_action_it_predicts(probe):
    out, _ = probe
    np.testing.assert_array_equal(out["logits"], out["logits_last"])
    assert np.abs(out["logits"] - out["logits_prev"]).max() > 1e-4  # earlier actions matter
    assert np.abs(out["logits"] - out["logits_obs"]).max() > 1e-4  # the current obs matters
    assert np.abs(out["logits"] - out["logits_task"]).max() > 1e-4  # so does the subgoal text


def test_padding_is_masked(probe):
    out, _ = probe
    np.testing.assert_allclose(out["logits"], out["logits_pad"], atol=1e-5)
    np.testing.assert_allclose(out["z_s"], out["z_s_pad"], atol=1e-5)
    tok, w = out["traj"]
    tok_pad, _ = out["traj_pad"]
    valid = w > 0
    np.testing.assert_allclose(tok[valid], tok_pad[valid], atol=1e-5)


def test_any_leading_dims(probe):
    out, _ = probe
    assert out["logits"].shape == (8, CFG.num_actions)
    np.testing.assert_allclose(out["logits_one"], out["logits"][0], atol=1e-5)
    np.testing.assert_allclose(out["logits_vmap"], out["logits"], atol=1e-5)
    np.testing.assert_allclose(out["z_hat_one"], out["z_hat"][0], atol=1e-5)


def test_inference_function_shapes(probe):
    out, batch = probe
    b, s = batch.subgoal_tokens.shape[:2]
    d = CFG.d_model
    assert out["z_hat"].shape == (b, 3, d)
    np.testing.assert_allclose(np.linalg.norm(out["z_hat"], axis=-1), 1.0, rtol=1e-4)
    assert np.abs(out["z_hat"][:, 0] - out["z_hat"][:, 1]).max() > 1e-5  # candidate matters
    assert out["text"].shape == (b, s, d) and out["z_s"].shape == (b, d)
    tok, w = out["traj"]
    assert tok.shape == (b, CFG.trajectory_window, d) and w.shape == (b, CFG.trajectory_window)
    np.testing.assert_array_equal(w, np.asarray(batch.trajectory.valid, np.float32))
    ptok, pw = out["prompt"]
    assert ptok.shape == (*batch.prompt_tokens.shape, d)
    np.testing.assert_array_equal(pw, np.asarray(batch.prompt_tokens > 0, np.float32))


@pytest.mark.parametrize(
    "name, modules",
    [
        (
            "full",
            {
                "text_encoder",
                "action_encoder",
                "action_head",
                "action_predictor",
                "score_action",
                "subgoal_encoder",
                "subgoal_predictor",
                "score_subgoal",
                "trajectory_encoder",
            },
        ),
        (
            "wo_subgoal_level",
            {
                "text_encoder",
                "action_encoder",
                "action_head",
                "action_predictor",
                "score_action",
                "trajectory_encoder",
            },
        ),
        (
            "wo_trajectory_level",
            {
                "text_encoder",
                "action_encoder",
                "action_head",
                "action_predictor",
                "score_action",
                "subgoal_encoder",
                "score_subgoal",
            },
        ),
        (
            "hpcc_st",
            {
                "text_encoder",
                "action_encoder",
                "action_head",
                "subgoal_encoder",
                "subgoal_predictor",
                "score_subgoal",
                "trajectory_encoder",
            },
        ),
        ("flat_head", {"text_encoder", "action_encoder", "action_head", "score_action"}),
    ],
)
def test_variants_are_configuration(name, modules):
    cfg = variants.get(name).apply(ExperimentConfig(model=CFG)).model
    shapes = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    assert set(shapes["params"]) == modules == set(cfg.module_names())
    if name == "flat_head":  # one decoder over the whole capped prefix
        pos = shapes["params"]["action_encoder"]["pos"]["pos"]
        assert pos.shape[0] == 2 * cfg.trajectory_window
    if name == "wo_subgoal_level":
        assert cfg.prediction_pairs == (("action", "trajectory"),)


def test_inference_functions_refuse_missing_levels():
    cfg = CFG.replace(use_subgoal_level=False)
    w = Window(jnp.zeros((3, CFG.obs_dim)), jnp.zeros((3,), jnp.int32), jnp.ones((3,), bool))
    with pytest.raises(ValueError, match="predict_subgoal needs"):
        predict_subgoal({}, cfg, w, jnp.zeros((2,), jnp.int32))


def test_pluggable_text_encoder():
    model = Recapa(CFG, text_factory=BagTextEncoder)
    shapes = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), model))
    assert "embed" in shapes["params"]["text_encoder"]
    out = jax.eval_shape(
        lambda p: subgoal_text_embeddings(p, model, jnp.ones((2, 3, 4), jnp.int32)), shapes
    )
    assert out.shape == (2, 3, CFG.d_model)


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(d_model=30, num_heads=4), "divisible"),
        (dict(subgoal_window=7, subgoal_stride=2), "multiple"),
        (dict(subgoal_window=3, subgoal_stride=1, action_window=4), "W_s > W_a"),
        (dict(flat_head=True), "flat_head"),
        (dict(text_encoder="bert"), "text_encoder"),
        (dict(window_pool="max"), "window_pool"),
        (dict(num_actions=0), "positive"),
    ],
)
def test_bad_model_config_raises(changes, match):
    with pytest.raises(ValueError, match=match):
        TINY.replace(**changes)


def test_wrong_window_length_raises(setup):
    params, batch = setup
    short = jax.tree.map(lambda x: x[:, 1:], batch.action)
    with pytest.raises(ValueError, match="action-level window must have 3 steps"):
        jax.eval_shape(
            lambda p: action_logits(p, CFG, short, batch.prompt_tokens, batch.subgoal_tokens[:, 0]),
            params,
        )


def test_missing_task_for_the_head_raises(setup):
    params, batch = setup
    with pytest.raises(ValueError, match="needs prompt_tokens"):
        action_logits(params, CFG, batch.action)


def test_window_pool_last_reads_the_anchor_step(setup):
    """Same weights: with one valid step (the anchor) the masked mean and the anchor's
    hidden state coincide; over a full window they differ."""
    params, batch = setup
    last = CFG.replace(window_pool="last")
    s = batch.subgoal
    only_anchor = s.replace(valid=jnp.zeros_like(s.valid).at[:, -1].set(True))
    z = jax.jit(
        lambda p, w: (subgoal_representation(p, CFG, w), subgoal_representation(p, last, w))
    )
    mean_one, last_one = z(params, only_anchor)
    np.testing.assert_allclose(mean_one, last_one, rtol=1e-5, atol=1e-6)
    mean_full, last_full = z(params, s)
    full = np.asarray(s.valid).sum(-1) > 1
    assert full.any()
    assert np.abs(np.asarray(mean_full - last_full))[full].max() > 1e-3
