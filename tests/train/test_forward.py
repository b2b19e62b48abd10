"""The forward head's fit (beyond the paper): the AUROC against a pairwise count, and the
fit on constructed data: it learns what the labels depend on and moves nothing else."""

import jax
import numpy as np

from recapa_jax.models import ModelConfig
from recapa_jax.models import recapa as rm
from recapa_jax.train.forward import auroc, fit_forward_head


def test_auroc_is_the_pairwise_count_with_ties_a_half():
    rng = np.random.default_rng(0)
    s = rng.integers(0, 5, 200).astype(float)  # many ties
    y = rng.random(200) < 0.3
    pos, neg = s[y], s[~y]
    pairs = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    assert np.isclose(auroc(s, y), pairs / (len(pos) * len(neg)))
    assert auroc([0.1, 0.9], [False, True]) == 1.0
    assert auroc([1.0, 2.0], [True, True]) is None


def test_fit_learns_the_candidates_outcome_and_moves_only_the_forward_head():
    cfg = ModelConfig(forward_head=True, forward_horizon=3, d_model=16, num_heads=2)
    params = rm.init_params(jax.random.PRNGKey(0), cfg)
    rng = np.random.default_rng(1)
    m, k, d = 400, 4, cfg.d_model
    cands = rng.integers(0, cfg.num_actions, (m, k))
    good = cands % 2 == 0  # progress iff the candidate's id is even, at every horizon
    scores = {
        "feature": rng.normal(size=(m, d)).astype(np.float32),
        "prompt_pooled": rng.normal(size=(m, d)).astype(np.float32),
        "goal_pooled": rng.normal(size=(m, d)).astype(np.float32),
        "cands": cands,
        "logits": rng.normal(size=(m, k)),
        "p_top1": rng.random(m),
        "episode": np.arange(m) // 4,
    }
    labels = {"progress": np.repeat(good[..., None], 3, -1), "acceptable": good}
    fitted, rep, held = fit_forward_head(params, cfg, scores, labels, 500, learning_rate=3e-3)
    assert rep["held_out_states"] == m // 5 and rep["horizon"] == 3
    assert len(rep["validation_curve"]) == 5 and 1 <= rep["best_validation"] <= 5
    assert rep["held_out_bce"] < 0.2 * rep["held_out_bce_base_rate"]
    assert rep["auroc_top1_wrong_forward"] > 0.9  # the top-1's own outcome is learned
    assert 0.35 < rep["auroc_top1_wrong_logit_margin"] < 0.65  # random logits: chance
    assert rep["held_out_forward_argmax_acceptable"] == rep["held_out_any_acceptable"]
    # the validation and test fifths, scored as the action tier scores them
    rows = np.nonzero(scores["episode"] % 5 >= 3)[0]
    np.testing.assert_array_equal(held["cands"], cands[rows])
    np.testing.assert_array_equal(held["acceptable"], good[rows])
    h = fitted, cfg, *(scores[k][rows] for k in ("feature", "prompt_pooled", "goal_pooled"))
    want = np.asarray(rm.forward_progress(*h, cands[rows], scores["logits"][rows]))
    np.testing.assert_allclose(held["sim"], want, rtol=1e-5, atol=1e-6)
    for name in params["params"]:
        same = jax.tree.map(np.array_equal, params["params"][name], fitted["params"][name])
        assert all(jax.tree.leaves(same)) == (name != "forward_head"), name
