"""Fitting the forward head (``ModelConfig.forward_head``) on executed counterfactuals.

Beyond the paper. After stage 2 the policy is frozen; its features at the states it
visits (:func:`recapa_jax.calibration.step_scores` with ``with_state``) and the outcomes
of its top-K candidates (:func:`recapa_jax.data.counterfactuals.counterfactual_labels`)
train the forward head alone, by binary cross-entropy on every (candidate, horizon)
label. A fifth of the tasks is held out; on them the report gives the head's loss against
a per-horizon base rate and the probe the correction needs: how well each score flags
"the policy's top-1 is wrong" (the oracle does not accept it), as an AUROC, the forward
score's (best candidate's predicted progress minus the top-1's) against the logit
margin's (second logit minus the first).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.stats import rankdata

from recapa_jax.models import recapa as rm


def auroc(scores, positive) -> float | None:
    """Area under the ROC curve of ``scores`` [M] for the boolean labels ``positive``
    [M] (ties count a half; the Mann-Whitney U over n_pos x n_neg); None without both
    classes."""
    scores, positive = np.asarray(scores, np.float64), np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if not n_pos or not n_neg:
        return None
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def fit_forward_head(
    params,
    model,
    scores: dict,
    labels: dict,
    steps: int,
    learning_rate: float = 1e-3,
    batch_size: int = 256,
    seed: int = 0,
) -> tuple[dict, dict]:
    """Train the forward head; every other parameter is kept.

    scores: :func:`~recapa_jax.calibration.step_scores` of the visited states with
    ``with_state=True`` (``feature``, ``prompt_pooled``, ``goal_pooled`` [M, d],
    ``cands``, ``logits`` [M, K], ``episode`` [M]); labels: ``progress`` [M, K, H],
    ``acceptable`` [M, K] of the same rows. -> (params, report).
    """
    m = rm.as_model(model)
    x = {k: jnp.asarray(scores[k]) for k in ("feature", "prompt_pooled", "goal_pooled", "cands")}
    y = jnp.asarray(labels["progress"], jnp.float32)
    held = np.asarray(scores["episode"]) % 5 == 4  # a fifth of the tasks
    train_rows = jnp.asarray(np.nonzero(~held)[0])
    tx = optax.adam(learning_rate)
    sub = params["params"]["forward_head"]

    def with_head(sub):
        return {**params, "params": {**params["params"], "forward_head": sub}}

    def logits_of(sub, rows):
        s = {k: v[rows] for k, v in x.items()}
        return rm.forward_logits(
            with_head(sub), m, s["feature"], s["prompt_pooled"], s["goal_pooled"], s["cands"]
        )

    def loss(sub, rows):
        return optax.sigmoid_binary_cross_entropy(logits_of(sub, rows), y[rows]).mean()

    @jax.jit
    def run(sub, key):
        def step(carry, k):
            sub, opt = carry
            rows = train_rows[jax.random.randint(k, (batch_size,), 0, train_rows.shape[0])]
            value, grad = jax.value_and_grad(loss)(sub, rows)
            upd, opt = tx.update(grad, opt, sub)
            return (optax.apply_updates(sub, upd), opt), value

        (sub, _), curve = jax.lax.scan(step, (sub, tx.init(sub)), jax.random.split(key, steps))
        return sub, curve

    sub, curve = run(sub, jax.random.PRNGKey(seed))
    fitted = with_head(sub)
    all_rows = jnp.arange(y.shape[0])
    prob = np.asarray(jax.nn.sigmoid(jax.jit(logits_of)(sub, all_rows)))  # [M, K, H]
    report = _report(prob, scores, labels, held, np.asarray(curve))
    return fitted, report


def _report(prob, scores, labels, held, curve) -> dict:
    """The held-out probe of a fitted head (see the module docstring)."""
    y = np.asarray(labels["progress"], np.float64)
    ok = np.asarray(labels["acceptable"], bool)
    eps = 1e-6

    def bce(p, t):
        p = np.clip(p, eps, 1 - eps)
        return float(-(t * np.log(p) + (1 - t) * np.log(1 - p)).mean())

    base = y[~held].mean(axis=(0, 1))  # [H] the training rows' rate per horizon
    fwd = prob.mean(-1)  # [M, K] the action tier's forward score
    logits = np.asarray(scores["logits"])
    wrong = ~ok[:, 0]
    h = held
    pick = fwd.argmax(-1)
    return {
        "states": int(len(y)),
        "held_out_states": int(h.sum()),
        "candidates": int(y.shape[1]),
        "horizon": int(y.shape[2]),
        "progress_rate": [float(v) for v in y.mean(axis=(0, 1))],
        "loss_first_last": [
            float(curve[: max(1, len(curve) // 20)].mean()),
            float(curve[-50:].mean()),
        ],
        "held_out_bce": bce(prob[h], y[h]),
        "held_out_bce_base_rate": bce(np.broadcast_to(base, y[h].shape), y[h]),
        "held_out_top1_wrong": float(wrong[h].mean()),
        "auroc_top1_wrong_forward": auroc(fwd[h].max(-1) - fwd[h, 0], wrong[h]),
        "auroc_top1_wrong_logit_margin": auroc(logits[h, 1] - logits[h, 0], wrong[h]),
        "held_out_top1_acceptable": float(ok[h, 0].mean()),
        "held_out_forward_argmax_acceptable": float(ok[h][np.arange(h.sum()), pick[h]].mean()),
        "held_out_any_acceptable": float(ok[h].any(-1).mean()),
    }
