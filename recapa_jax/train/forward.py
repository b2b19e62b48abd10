"""Fitting the forward head (``ModelConfig.forward_head``) on executed counterfactuals.

Beyond the paper. After stage 2 the policy is frozen; its features at the states it
visits (:func:`recapa_jax.calibration.step_scores` with ``with_state``) and the outcomes
of its top-K candidates (:func:`recapa_jax.data.counterfactuals.counterfactual_labels`)
train the forward head alone, by binary cross-entropy on every (candidate, horizon)
label. The tasks split into training, validation (early stopping) and test; on the test
tasks the report gives the head's loss against a per-horizon base rate and the probe
the correction needs: how well each score flags "the policy's top-1 is wrong" (the
oracle does not accept it), as an AUROC, the forward score's (best candidate's predicted
progress minus the top-1's) against the logit margin's (second logit minus the first).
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


EVAL_EVERY = 100  # Adam steps between validations (early stopping)


def fit_forward_head(
    params,
    model,
    scores: dict,
    labels: dict,
    steps: int,
    learning_rate: float = 1e-3,
    batch_size: int = 256,
    seed: int = 0,
) -> tuple[dict, dict, dict]:
    """Train the forward head; every other parameter is kept.

    scores: :func:`~recapa_jax.calibration.step_scores` of the visited states with
    ``with_state=True`` (``feature``, ``prompt_pooled``, ``goal_pooled`` [M, d],
    ``cands``, ``logits`` [M, K], ``p_top1`` [M], ``episode`` [M]); labels: ``progress``
    [M, K, H], ``acceptable`` [M, K] of the same rows. The tasks split by index into
    training (3/5), validation (1/5: the head kept is the one with the lowest validation
    loss, checked every :data:`EVAL_EVERY` steps) and test (1/5: the report's probe).
    -> (params, report, the held-out (validation and test) states scored by the fitted
    head as the action tier scores them: ``sim`` [M', K] with ``cands``, ``logits``,
    ``p_top1``, ``acceptable``, for fitting its thresholds on the policy's own states).
    """
    m = rm.as_model(model)
    names = ("feature", "prompt_pooled", "goal_pooled", "cands", "logits")
    x = [jnp.asarray(scores[k]) for k in names]
    y = jnp.asarray(labels["progress"], jnp.float32)
    fold = np.asarray(scores["episode"]) % 5
    train_rows, val_rows = (jnp.asarray(np.nonzero(f)[0]) for f in (fold < 3, fold == 3))

    def with_head(sub):
        return {**params, "params": {**params["params"], "forward_head": sub}}

    def logits_of(sub, rows):
        return rm.forward_logits(with_head(sub), m, *(v[rows] for v in x))

    def loss(sub, rows):
        return optax.sigmoid_binary_cross_entropy(logits_of(sub, rows), y[rows]).mean()

    head = params["params"]["forward_head"]
    best, curve = _fit(loss, head, train_rows, val_rows, steps, learning_rate, batch_size, seed)
    prob = np.asarray(jax.nn.sigmoid(jax.jit(logits_of)(best, jnp.arange(y.shape[0]))))
    report = _report(prob, scores, labels, fold == 4, curve)
    return with_head(best), report, _held_out_states(prob, scores, labels, fold >= 3)


def _fit(loss, sub, train_rows, val_rows, steps, learning_rate, batch_size, seed):
    """Adam on ``loss(sub, rows)`` over random batches of ``train_rows`` -> (the ``sub`` of
    the lowest ``val_rows`` loss, checked every :data:`EVAL_EVERY` steps, the curve)."""
    tx = optax.adam(learning_rate)

    @jax.jit
    def segment(sub, opt, key):  # EVAL_EVERY Adam steps, then the validation loss
        def step(carry, k):
            sub, opt = carry
            rows = train_rows[jax.random.randint(k, (batch_size,), 0, train_rows.shape[0])]
            value, grad = jax.value_and_grad(loss)(sub, rows)
            upd, opt = tx.update(grad, opt, sub)
            return (optax.apply_updates(sub, upd), opt), value

        (sub, opt), curve = jax.lax.scan(step, (sub, opt), jax.random.split(key, EVAL_EVERY))
        return sub, opt, curve.mean(), loss(sub, val_rows)

    opt, key = tx.init(sub), jax.random.PRNGKey(seed)
    best, best_val, curve = sub, float(loss(sub, val_rows)), []
    for _ in range(-(-steps // EVAL_EVERY)):
        key, k = jax.random.split(key)
        sub, opt, train_loss, val = segment(sub, opt, k)
        curve.append((float(train_loss), float(val)))
        if float(val) < best_val:
            best, best_val = sub, float(val)
    return best, curve


def _held_out_states(prob, scores, labels, held) -> dict:
    """The ``held`` rows as the action tier scores them (``sim``: rm.forward_progress)."""
    sim = prob.mean(-1)[held]
    return {
        "sim": sim,
        "traj": np.zeros_like(sim),
        **{k: np.asarray(scores[k])[held] for k in ("cands", "logits", "p_top1")},
        "acceptable": np.asarray(labels["acceptable"], bool)[held],
    }


def _report(prob, scores, labels, h, curve) -> dict:
    """The probe of a fitted head on the ``h`` (held-out test) rows (module docstring);
    ``curve``: (training loss, validation loss) per validation."""
    y = np.asarray(labels["progress"], np.float64)
    ok = np.asarray(labels["acceptable"], bool)

    def bce(p, t):
        if not t.size:
            return None
        p = np.clip(p, 1e-6, 1 - 1e-6)
        return float(-(t * np.log(p) + (1 - t) * np.log(1 - p)).mean())

    base = y[~h].mean(axis=(0, 1))  # [H] the other rows' rate per horizon
    fwd = prob.mean(-1)  # [M, K] the action tier's forward score
    logits = np.asarray(scores["logits"])
    wrong = ~ok[:, 0]
    pick = fwd.argmax(-1)

    def rate(x):  # None on an empty test split (a tiny run)
        return float(x.mean()) if x.size else None

    return {
        "states": int(len(y)),
        "held_out_states": int(h.sum()),
        "candidates": int(y.shape[1]),
        "horizon": int(y.shape[2]),
        "progress_rate": [float(v) for v in y.mean(axis=(0, 1))],
        "validation_curve": [[round(a, 4), round(b, 4)] for a, b in curve],
        "best_validation": int(np.argmin([b for _, b in curve])) + 1 if curve else 0,
        "held_out_bce": bce(prob[h], y[h]),
        "held_out_bce_base_rate": bce(np.broadcast_to(base, y[h].shape), y[h]),
        "held_out_top1_wrong": rate(wrong[h]),
        "auroc_top1_wrong_forward": auroc(fwd[h].max(-1) - fwd[h, 0], wrong[h]),
        "auroc_top1_wrong_logit_margin": auroc(logits[h, 1] - logits[h, 0], wrong[h]),
        "held_out_top1_acceptable": rate(ok[h, 0]),
        "held_out_forward_argmax_acceptable": rate(ok[h][np.arange(h.sum()), pick[h]]),
        "held_out_any_acceptable": rate(ok[h].any(-1)),
    }
