"""L_total composition, the other loss terms against NumPy, and gradient routing:
which parameters each loss term reaches, and that switched-off terms reach none."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.data.synthetic import (
    SyntheticConfig,
    make_synthetic_episodes,
    model_config_for,
    simple_hard_negatives,
)
from recapa_jax.data.windows import make_batch
from recapa_jax.losses import (
    LossConfig,
    behaviour_cloning,
    stage1_terms,
    stage2_terms,
    subgoal_alignment_loss,
    total_loss,
)
from recapa_jax.models import ModelConfig, init_params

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
KEY = jax.random.PRNGKey(7)


@pytest.fixture(scope="module")
def setup():
    sc = SyntheticConfig()
    cfg = model_config_for(sc, TINY)
    episodes = make_synthetic_episodes(16, sc, seed=3)
    batch = jax.jit(
        lambda e: make_batch(
            jax.random.PRNGKey(1),
            e,
            cfg,
            8,
            2,
            simple_hard_negatives(sc.num_actions),
            with_positive=True,
        )
    )(episodes)
    params = jax.jit(lambda: init_params(jax.random.PRNGKey(0), cfg))()
    return cfg, params, batch


def _routing(params, cfg, loss_cfg, batch):
    """({term: {module: sum |d term / d module params|}}, {term: value}) from one jacrev
    program; "total" is L_total."""
    names = sorted(jax.eval_shape(lambda p: stage2_terms(p, cfg, loss_cfg, batch, KEY)[0], params))

    def vec(p):
        total, metrics = total_loss(p, cfg, loss_cfg, batch, KEY)
        values = jnp.stack([metrics[n] for n in names] + [total])
        return values, values

    @jax.jit
    def jac(p):
        j, values = jax.jacrev(vec, has_aux=True)(p)
        norms = {
            m: sum(jnp.abs(x).reshape(x.shape[0], -1).sum(1) for x in jax.tree.leaves(t))
            for m, t in j["params"].items()
        }
        return norms, values

    per_module, values = jax.device_get(jac(params))
    keys = [*names, "total"]
    grads = {n: {m: float(v[i]) for m, v in per_module.items()} for i, n in enumerate(keys)}
    return grads, dict(zip(keys, map(float, values), strict=True))


@pytest.fixture(scope="module")
def routing_and_values(setup):
    cfg, params, batch = setup
    return _routing(params, cfg, LossConfig(), batch)


@pytest.fixture(scope="module")
def routing(routing_and_values):
    return routing_and_values[0]


REACHES = {  # term -> modules it must reach (every other module: exactly zero gradient)
    "bc": {"action_encoder", "action_head", "text_encoder"},  # the head reads the task
    "pred_action": {"action_encoder", "action_predictor"},
    "pred_subgoal": {"subgoal_encoder", "subgoal_predictor"},
    "score_action": {"action_encoder", "score_action", "text_encoder"},
    "score_subgoal": {"subgoal_encoder", "score_subgoal", "text_encoder"},
    # nu is stop-gradient (ModelConfig.prompt_tokens): the alignment cannot move the
    # prompt tokens towards the trajectory tokens (that collapsed both onto one point)
    "align": {"trajectory_encoder"},
    "subgoal": {"subgoal_encoder", "text_encoder"},
    "subgoal_pred": {"action_encoder", "action_predictor", "text_encoder"},
    # the ranking losses train the tiers' scores on the candidates they rank
    "rank_action": {"action_encoder", "action_predictor", "text_encoder"},
    "rank_trajectory": {"trajectory_encoder"},
}


def test_every_term_present(routing):
    assert set(routing) == set(REACHES) | {"total"}


@pytest.mark.parametrize("term", sorted(REACHES))
def test_gradient_routing(routing, term):
    g = routing[term]
    for module, value in g.items():
        if module in REACHES[term]:
            assert value > 0, f"{term} gives no gradient to {module}"
        else:
            assert value == 0.0, f"{term} leaks gradient {value} into {module}"


def test_prediction_loss_never_reaches_the_target_encoder(routing):
    # L_pred^l: gradient to the level-l encoder and predictor, none to level l+1 (targets
    # and their hard negatives are detached).
    assert routing["pred_action"]["subgoal_encoder"] == 0.0
    assert routing["pred_subgoal"]["trajectory_encoder"] == 0.0
    assert routing["pred_action"]["action_encoder"] > 0
    assert routing["pred_subgoal"]["subgoal_encoder"] > 0


def test_total_reaches_every_module(routing):
    assert all(v > 0 for v in routing["total"].values())


def test_total_is_the_weighted_sum_with_paper_defaults(routing_and_values):
    lc = LossConfig()
    assert (lc.lambda_pred, lc.lambda_score, lc.lambda_sinkhorn) == (0.5, 0.2, 0.1)
    t = routing_and_values[1]
    want = (
        t["bc"]
        + t["subgoal"]
        + t["subgoal_pred"]
        + 0.5 * (t["pred_action"] + t["pred_subgoal"])
        + 0.2 * (t["score_action"] + t["score_subgoal"])
        + 0.1 * t["align"]
        + 0.5 * (t["rank_action"] + t["rank_trajectory"])
    )
    np.testing.assert_allclose(t["total"], want, rtol=1e-5)
    assert all(np.isfinite(v) for v in t.values()) and t["align"] >= -1e-4


def test_prompt_token_modes(setup):
    # "trainable" (the first build): the alignment reaches the text encoder, which let it
    # collapse nu onto mu; "frozen": a separate prompt-token encoder that nothing trains
    cfg, params, batch = setup
    lc = LossConfig(lambda_rank_action=0.0, lambda_rank_trajectory=0.0)
    grads, _ = _routing(params, cfg.replace(prompt_tokens="trainable"), lc, batch)
    assert grads["align"]["text_encoder"] > 0
    frozen = cfg.replace(prompt_tokens="frozen")
    p_frozen = jax.jit(lambda: init_params(jax.random.PRNGKey(0), frozen))()
    assert "prompt_token_encoder" in p_frozen["params"]
    grads, _ = _routing(p_frozen, frozen, lc, batch)
    assert grads["total"]["prompt_token_encoder"] == 0.0
    assert grads["align"]["text_encoder"] == 0.0 and grads["align"]["trajectory_encoder"] > 0


def test_switched_off_losses_give_zero_gradient(setup):
    # Score field, prediction and ranking off, KL in place of Sinkhorn (KL+Score-field).
    cfg, params, batch = setup
    off = LossConfig(
        use_score=False,
        use_prediction=False,
        alignment="kl",
        lambda_rank_action=0.0,
        lambda_rank_trajectory=0.0,
    )
    grads, values = _routing(params, cfg, off, batch)
    assert set(grads) == {"bc", "align", "subgoal", "subgoal_pred", "total"}
    for module in ("score_action", "score_subgoal", "subgoal_predictor"):
        assert grads["total"][module] == 0.0, module
    assert grads["align"]["trajectory_encoder"] > 0 and np.isfinite(values["align"])


def test_separate_coupling_and_no_alignment(setup):
    # coupling "separate": the predictors read stop_gradient(z^l); alignment "none": the
    # trajectory encoder (trained only by the alignment in stage 2) gets nothing.
    cfg, params, batch = setup
    sep = cfg.replace(stop_gradient_between_levels=True)
    lc = LossConfig(
        use_score=False,
        alignment="none",
        use_bc=False,
        use_subgoal_alignment=False,
        lambda_rank_action=0.0,
        lambda_rank_trajectory=0.0,
    )
    grads, _ = _routing(params, sep, lc, batch)
    assert set(grads) == {"pred_action", "pred_subgoal", "total"}
    assert grads["pred_action"]["action_encoder"] == 0.0
    assert grads["pred_action"]["action_predictor"] > 0
    assert grads["pred_subgoal"]["subgoal_encoder"] == 0.0
    assert grads["pred_subgoal"]["subgoal_predictor"] > 0
    assert grads["total"]["trajectory_encoder"] == 0.0


def test_stage1_terms(setup):
    cfg, params, batch = setup
    terms, metrics = jax.jit(lambda p: stage1_terms(p, cfg, LossConfig(), batch, KEY))(params)
    assert set(terms) == {"contrast_action", "contrast_subgoal", "contrast_trajectory"}
    assert all(np.isfinite(float(v)) and float(v) > 0 for v in terms.values())


def test_stage1_requires_positives(setup):
    cfg, params, batch = setup
    with pytest.raises(ValueError, match="positives"):
        stage1_terms(params, cfg, LossConfig(), batch.replace(positive=None), KEY)


def test_alignment_needs_the_trajectory_level(setup):
    cfg, params, batch = setup
    no_traj = cfg.replace(use_trajectory_level=False)
    p = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), no_traj))
    b = batch.replace(
        trajectory=None, negatives={k: v for k, v in batch.negatives.items() if k != "trajectory"}
    )
    with pytest.raises(ValueError, match="use_trajectory_level"):
        jax.eval_shape(lambda p: stage2_terms(p, no_traj, LossConfig(), b, KEY), p)


def test_behaviour_cloning_matches_numpy():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(5, 4))
    labels = np.array([0, 3, 1, 1, 2])
    loss, m = behaviour_cloning(jnp.asarray(logits, jnp.float32), jnp.asarray(labels))
    lse = np.log(np.exp(logits).sum(1))
    np.testing.assert_allclose(float(loss), np.mean(lse - logits[np.arange(5), labels]), rtol=1e-5)
    np.testing.assert_allclose(float(m["acc"]), np.mean(logits.argmax(1) == labels))


def test_subgoal_alignment_matches_numpy():
    rng = np.random.default_rng(2)
    b, s, d = 4, 3, 6
    z = rng.normal(size=(b, d))
    text = rng.normal(size=(b, s, d))
    tokens = np.array(
        [
            [[2, 5], [3, 6], [2, 5]],  # subgoals 0 and 2 share a text
            [[4, 7], [3, 6], [0, 0]],
            [[2, 5], [4, 6], [0, 0]],
            [[3, 7], [2, 6], [4, 5]],
        ]
    )
    num = np.array([3, 2, 2, 3])
    target = np.array([0, 1, 0, 2])
    tau = 0.2
    loss, m = subgoal_alignment_loss(
        jnp.asarray(z, jnp.float32),
        jnp.asarray(text, jnp.float32),
        jnp.asarray(tokens),
        jnp.asarray(num),
        jnp.asarray(target),
        temperature=tau,
    )

    def unit(x):
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    zn, tn = unit(z), unit(text)
    losses, correct = [], []
    for i in range(b):
        tt = tokens[i, target[i]]
        pos = zn[i] @ tn[i, target[i]] / tau
        logits = [pos]
        for j in range(num[i]):
            if j != target[i] and not np.array_equal(tokens[i, j], tt):
                logits.append(zn[i] @ tn[i, j] / tau)
        for k in range(b):
            if not np.array_equal(tokens[k, target[k]], tt):
                logits.append(zn[i] @ tn[k, target[k]] / tau)
        losses.append(np.log(np.exp(logits).sum()) - pos)
        pred = int(np.argmax([zn[i] @ tn[i, j] for j in range(num[i])]))
        correct.append(np.array_equal(tokens[i, pred], tt))
    np.testing.assert_allclose(float(loss), np.mean(losses), rtol=1e-5)
    np.testing.assert_allclose(float(m["acc"]), np.mean(correct))


def test_loss_config_validation():
    with pytest.raises(ValueError, match="alignment"):
        LossConfig(alignment="wasserstein")
    with pytest.raises(ValueError, match="sigmas"):
        LossConfig(sigmas=(0.0,))
    with pytest.raises(ValueError, match="temperature"):
        LossConfig(temperature=-1.0)


def test_prompt_ranking_extends_the_trajectory_ranking(setup):
    # rank_prompts > 0 adds the expert trajectory scored against other anchors' prompts as
    # candidates its own prompt must beat; only the trajectory encoder is trained by it
    cfg, params, batch = setup
    lc = LossConfig(lambda_rank_action=0.0)
    base = jax.jit(lambda p: stage2_terms(p, cfg, lc, batch, KEY)[0])(params)
    more = jax.jit(lambda p: stage2_terms(p, cfg, lc.replace(rank_prompts=2), batch, KEY)[0])(
        params
    )
    assert np.isfinite(float(more["rank_trajectory"]))
    assert float(more["rank_trajectory"]) > float(base["rank_trajectory"])  # more negatives
    for name in set(base) - {"rank_trajectory"}:
        np.testing.assert_allclose(float(more[name]), float(base[name]), rtol=1e-6)
