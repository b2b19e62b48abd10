"""Work once per step: the shared paths equal the recompute paths on the same params.

- a window's copies with other last actions (hard negatives, candidates), encoded in one
  packed pass (causal) or with shared observation embeddings (bidirectional), equal
  encoding each copy's whole window;
- the rollout's functions of carried encodings (observation embeddings per step, text
  embeddings per episode) equal the functions of raw windows.
"""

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
from recapa_jax.models import ModelConfig, Recapa, init_params
from recapa_jax.models import recapa as rm
from recapa_jax.models.types import Window

SC = SyntheticConfig()
BASE = ModelConfig(
    d_model=16,
    num_heads=2,
    head_hidden=32,
    score_hidden=32,
    action_window=3,
    subgoal_window=6,
    subgoal_stride=2,
    trajectory_window=10,
    action_layers=2,
    trajectory_layers=2,
)
TOL = dict(atol=1e-6, rtol=1e-5)


def _setup(attention, **overrides):
    cfg = model_config_for(SC, BASE.replace(window_attention=attention, **overrides))
    episodes = make_synthetic_episodes(8, SC, seed=5)
    neg = simple_hard_negatives(SC.num_actions)
    batch = jax.jit(lambda e: make_batch(jax.random.PRNGKey(2), e, cfg, 6, 3, neg))(episodes)
    params = jax.jit(lambda: init_params(jax.random.PRNGKey(0), cfg))()
    return cfg, params, batch


@pytest.fixture(scope="module", params=["causal", "bidirectional"])
def setup(request):
    return _setup(request.param)


def _full(params, cfg, level, window, actions):
    """Reference: each copy's whole window encoded on its own."""
    copies = Window(
        obs=jnp.broadcast_to(window.obs[:, None], (*actions.shape, window.obs.shape[-1])),
        actions=actions,
        valid=jnp.broadcast_to(window.valid[:, None], actions.shape),
    )
    return Recapa(cfg).apply(params, level, copies, method=Recapa.encode)


@pytest.mark.parametrize("level", ["action", "subgoal", "trajectory"])
def test_copies_equal_whole_windows(setup, level):
    cfg, params, batch = setup
    m = Recapa(cfg)
    window = getattr(batch, level)
    suffix = m.apply(params, level, method=Recapa.negative_suffix)
    rng = np.random.default_rng(0)
    acts = np.array(
        jnp.broadcast_to(
            window.actions[:, None], (*window.actions.shape[:1], 4, window.actions.shape[-1])
        )
    )
    acts[..., -suffix:] = rng.integers(0, cfg.num_actions, acts[..., -suffix:].shape)
    acts = jnp.asarray(acts)
    base, copies = m.apply(
        params, level, window, {"x": (acts, suffix)}, method=Recapa.encode_variants
    )
    ref = _full(params, cfg, level, window, acts)
    whole = m.apply(params, level, window, method=Recapa.encode)
    np.testing.assert_allclose(base.z, whole.z, **TOL)
    np.testing.assert_allclose(copies["x"].z, ref.z, **TOL)
    valid = np.asarray(ref.mask)
    for field in ("hidden", "tokens"):
        if getattr(ref, field) is None:
            continue
        want = np.asarray(getattr(ref, field))[valid]
        # unnormalised states (|h| up to ~3): 1e-6 of the tensor's scale, as float32's
        # summation order allows (a near-zero entry differed by 1.05e-6 under flax 0.12.8)
        atol = TOL["atol"] * max(1.0, float(np.abs(want).max()))
        got = np.asarray(getattr(copies["x"], field))[valid]
        np.testing.assert_allclose(got, want, atol=atol, rtol=TOL["rtol"])
    if ref.policy is not None:
        np.testing.assert_allclose(copies["x"].policy, ref.policy, **TOL)


def test_train_forward_equals_recompute(setup):
    """The stage-2 forward pass's negatives, alignment window and ranking candidates
    equal the windows encoded one by one."""
    cfg, params, batch = setup
    m = Recapa(cfg)
    forward = jax.jit(m.apply, static_argnums=(2, 3, 4, 5, 6, 7), static_argnames="method")
    out = forward(
        params,
        batch,
        (0.1,),
        True,
        False,
        True,
        2,
        ("action", "trajectory"),
        method=Recapa.train_forward,
    )
    for lv in ("subgoal", "trajectory"):
        ref = _full(params, cfg, lv, getattr(batch, lv), batch.negatives[lv])
        np.testing.assert_allclose(out["z_neg"][lv], ref.z, **TOL)
    sub = batch.subgoal
    masked = sub.actions.at[:, -1].set(cfg.unknown_action)[:, None]
    np.testing.assert_allclose(
        out["z_align"]["subgoal"], _full(params, cfg, "subgoal", sub, masked).z[:, 0], **TOL
    )
    top = jax.lax.top_k(out["logits"], 2)[1]
    cands = jnp.concatenate([batch.label[:, None], top], 1)
    for lv in ("action", "trajectory"):
        w = getattr(batch, lv)
        acts = jnp.concatenate([rm.candidate_actions(w.actions, cands), batch.negatives[lv]], 1)
        ref = _full(params, cfg, lv, w, acts)
        if lv == "trajectory":
            valid = np.asarray(ref.mask)
            got = np.asarray(out["rank_traj_tokens"])[valid]
            np.testing.assert_allclose(got, np.asarray(ref.tokens)[valid], **TOL)
        else:
            z = m.apply(params, "action", ref.hidden, ref.mask, method=Recapa.predict)
            np.testing.assert_allclose(out["rank_action_z"], z, **TOL)


def test_carried_encodings_equal_raw_windows(setup):
    """The rollout's per-step functions of carried embeddings equal those of raw
    windows (the functions calibration and the probes call)."""
    cfg, params, batch = setup
    emb = rm.step_embeddings(params, cfg, batch.trajectory.obs)  # [B, L, d] per level
    cands = jnp.tile(jnp.arange(3)[None], (batch.label.shape[0], 1))
    aw = batch.action

    def carried(level, window):
        steps = window.obs.shape[-2]
        full = rm.step_embeddings(params, cfg, window.obs)[level]
        assert full.shape[-2] == steps
        return window.replace(obs=full)

    pooled_p = rm.text_pooled(params, cfg, batch.prompt_tokens)
    goal = batch.subgoal_tokens[:, 0]
    np.testing.assert_allclose(
        rm.head_logits(
            params,
            cfg,
            rm.policy_feature(params, cfg, carried("action", aw)),
            pooled_p,
            rm.text_pooled(params, cfg, goal),
        ),
        rm.action_logits(params, cfg, aw, batch.prompt_tokens, goal),
        **TOL,
    )
    ref = rm.l2_normalize(
        Recapa(cfg).apply(
            params,
            "action",
            _full(params, cfg, "action", aw, rm.candidate_actions(aw.actions, cands)).hidden,
            _full(params, cfg, "action", aw, rm.candidate_actions(aw.actions, cands)).mask,
            method=Recapa.predict,
        )
    )
    np.testing.assert_allclose(
        rm.candidate_subgoal_predictions(params, cfg, carried("action", aw), cands), ref, **TOL
    )
    tw = batch.trajectory
    tok, w = rm.candidate_trajectory_tokens(params, cfg, carried("trajectory", tw), cands)
    full = _full(params, cfg, "trajectory", tw, rm.candidate_actions(tw.actions, cands))
    valid = np.asarray(full.mask)
    np.testing.assert_allclose(
        np.asarray(tok)[valid], np.asarray(rm.l2_normalize(full.tokens))[valid], **TOL
    )
    np.testing.assert_allclose(w, full.mask.astype(jnp.float32))
    del emb


def _raw_window(obs_seq, acts, t, length, stride, unknown):
    """The training-side window ending at step t (a_t unknown) from raw observations."""
    steps = t - stride * (length - 1 - np.arange(length))
    valid = steps >= 0
    safe = np.maximum(steps, 0)
    actions = np.where(valid, acts[safe], unknown)
    actions[-1] = unknown
    obs = np.where(valid[:, None], obs_seq[safe], 0.0)
    return Window(obs=jnp.asarray(obs), actions=jnp.asarray(actions), valid=jnp.asarray(valid))


@pytest.mark.parametrize("readout", [False, True], ids=["plain", "goal_readout"])
def test_policy_carry_equals_recomputed_windows(readout):
    """Twelve steps of the rollout policy (embeddings appended per step, strided subgoal
    view, text once per episode; with the goal readout or not) against every score
    recomputed from raw windows."""
    import dataclasses

    from recapa_jax.inference import CorrectionConfig, make_policy, policy_params
    from recapa_jax.ot import sinkhorn_divergence
    from recapa_jax.rollout import AgentView

    extra = dict(entity_view=(2, 4), goal_readout=True) if readout else {}
    cfg, params, batch = _setup("causal", **extra)
    cc = dataclasses.replace(
        CorrectionConfig(traced_tiers=False, top_k=3, action_gate=0.0, trajectory_gate=0.0),
        use_action_tier=True,
        use_subgoal_tier=False,
        use_trajectory_tier=True,
    )
    pol = make_policy(cfg, cc)
    pp = policy_params(params, cc)
    rng = np.random.default_rng(1)
    steps = 12
    obs_seq = rng.normal(size=(steps, cfg.obs_dim)).astype(np.float32)
    prompt, goals = batch.prompt_tokens[0], batch.subgoal_tokens[0]

    def view(t):
        return AgentView(
            obs=jnp.asarray(obs_seq[t]),
            t=jnp.int32(t),
            prompt_tokens=prompt,
            subgoal_tokens=goals,
            num_subgoals=jnp.int32(goals.shape[0]),
            marker_subgoal=jnp.int32(0),
        )

    act, observe = jax.jit(pol.act), jax.jit(pol.observe)
    text = rm.subgoal_text_embeddings(params, cfg, goals)[0]
    nu, nu_w = rm.prompt_tokens(params, cfg, prompt)

    @jax.jit
    def reference(aw, sw, tw):
        logits = rm.action_logits(params, cfg, aw, prompt, goals[0])
        top = jax.lax.top_k(logits, 3)[1]
        mu, mu_w = rm.trajectory_tokens(
            params, cfg, tw.replace(actions=tw.actions.at[-1].set(top[0]))
        )
        eps, iters = cc.sinkhorn_epsilon, cc.sinkhorn_iters
        return {
            "action": top[0],
            "p_top1": jax.nn.softmax(logits)[top[0]],
            "align_action": rm.predict_subgoal(params, cfg, aw, top)[0] @ text,
            "align_subgoal": rm.subgoal_representation(params, cfg, sw) @ text,
            "align_trajectory": -sinkhorn_divergence(
                mu, nu, mu_w, nu_w, epsilon=eps, num_iters=iters
            ),
        }

    carry = pol.init(pp, None, view(0))
    acts = np.zeros(steps, np.int32)
    ua = cfg.unknown_action
    for t in range(steps):
        action, carry, ex = act(pp, carry, view(t), None)
        carry = observe(pp, carry, view(t), action)
        acts[t] = int(action)
        ref = reference(
            _raw_window(obs_seq, acts, t, cfg.action_window_len, 1, ua),
            _raw_window(obs_seq, acts, t, cfg.subgoal_window_len, cfg.subgoal_stride, ua),
            _raw_window(obs_seq, acts, t, cfg.trajectory_window, 1, ua),
        )
        assert int(action) == int(ref["action"])
        for key in ("p_top1", "align_action", "align_subgoal"):
            np.testing.assert_allclose(ex[key], ref[key], **TOL)
        np.testing.assert_allclose(ex["align_trajectory"], ref["align_trajectory"], atol=1e-5)
