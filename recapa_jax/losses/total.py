"""L_total composition (paper Section 3.4) and LossConfig.

Stage 2 (joint fine-tuning)::

    L_total = sum_{(l, l+1)} lambda_pred * L_pred^l            InfoNCE, targets detached
            + sum_{l in action, subgoal} lambda_score * L_score^l   denoising score matching
            + lambda_sinkhorn * L_align(mu = trajectory tokens, nu = prompt tokens)
            + lambda_bc * L_bc                                 action head, cross-entropy
            + lambda_subgoal * (L_subgoal(z^s) + L_subgoal(z_hat^s))   subgoal-text alignment
            + lambda_rank_action * L_rank(sim(z_hat^s(candidate), subgoal text))
            + lambda_rank_trajectory * L_rank(-S_eps(mu(candidate), nu))

with the paper's defaults lambda_pred 0.5, lambda_score 0.2, lambda_sinkhorn 0.1
(lambda_bc and lambda_subgoal are ours, 1.0). The two ranking terms
(:mod:`recapa_jax.losses.ranking`) are beyond the paper: they train the action tier's
similarity and the trajectory tier's score on what they rank at inference, the expert's
action against the policy's own top-K alternatives and the four hard-negative types
(``lambda_rank_* = 0`` is the paper's loss, the ``paper_losses`` variant). The subgoal
alignment reads z^s of the window with a_t unknown when the subgoal tier scores it that
way (``ModelConfig.subgoal_window_mode``). Stage 1 (contrastive pre-training of the
window encoders) is, for every encoder level, an InfoNCE between the anchor window and a
window of the same episode on the same subgoal (positive), against the hard-negative
windows at that level and the in-batch windows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from recapa_jax.losses.behaviour_cloning import behaviour_cloning
from recapa_jax.losses.infonce import distinct_anchor_mask, info_nce
from recapa_jax.losses.ranking import candidate_ranking_loss
from recapa_jax.losses.score_matching import REDUCTIONS, WEIGHTINGS, dsm_loss
from recapa_jax.losses.subgoal_alignment import subgoal_alignment_loss
from recapa_jax.models.recapa import Recapa, as_model
from recapa_jax.models.transformer import l2_normalize
from recapa_jax.models.types import Batch
from recapa_jax.ot import ALIGNMENTS, alignment_divergence


@dataclass(frozen=True)
class LossConfig:
    """Loss weights, temperatures, noise levels and the loss ablation switches."""

    lambda_pred: float = 0.5
    lambda_score: float = 0.2
    lambda_sinkhorn: float = 0.1
    lambda_bc: float = 1.0
    lambda_subgoal: float = 1.0
    temperature: float = 0.1
    subgoal_temperature: float = 0.1
    in_batch_negatives: bool = True
    hard_negatives: bool = True
    sigmas: tuple[float, ...] = (0.1,)
    score_weighting: str = "sigma2"
    score_reduction: str = "mean"
    alignment: str = "sinkhorn"
    sinkhorn_epsilon: float = 0.05
    sinkhorn_iters: int = 30
    use_prediction: bool = True
    use_score: bool = True
    use_bc: bool = True
    use_subgoal_alignment: bool = True
    align_predicted_subgoal: bool = True
    # ranking losses (beyond the paper; 0 = off)
    lambda_rank_action: float = 0.5
    lambda_rank_trajectory: float = 0.5
    rank_candidates: int = 4
    # the trajectory ranking also puts the expert trajectory's own prompt above this many
    # other prompts of the batch (0 = candidate actions and hard negatives only)
    rank_prompts: int = 0
    rank_temperature: float = 0.1
    rank_trajectory_temperature: float = 0.05

    def __post_init__(self):
        object.__setattr__(self, "sigmas", tuple(float(s) for s in self.sigmas))
        if not self.sigmas or min(self.sigmas) <= 0:
            raise ValueError(f"LossConfig.sigmas must be positive, got {self.sigmas}")
        names = [f.name for f in dataclasses.fields(self)]
        for name in (n for n in names if n.endswith(("temperature", "epsilon"))):
            if getattr(self, name) <= 0:
                raise ValueError(f"LossConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in (n for n in names if n.startswith("lambda_")):
            if getattr(self, name) < 0:
                raise ValueError(f"LossConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.alignment not in ALIGNMENTS:
            raise ValueError(f"LossConfig.alignment={self.alignment!r}; expected {ALIGNMENTS}")
        if self.score_weighting not in WEIGHTINGS:
            raise ValueError(f"LossConfig.score_weighting={self.score_weighting!r}")
        if self.score_reduction not in REDUCTIONS:
            raise ValueError(f"LossConfig.score_reduction={self.score_reduction!r}")
        if self.sinkhorn_iters <= 0:
            raise ValueError(f"LossConfig.sinkhorn_iters must be > 0, got {self.sinkhorn_iters}")
        if self.rank_candidates < 1:
            raise ValueError(f"LossConfig.rank_candidates must be >= 1, got {self.rank_candidates}")
        if self.rank_prompts < 0:
            raise ValueError(f"LossConfig.rank_prompts must be >= 0, got {self.rank_prompts}")

    @property
    def rank_levels(self) -> tuple[str, ...]:
        """Levels whose correction score gets a ranking loss (lambda > 0)."""
        lams = {"action": self.lambda_rank_action, "trajectory": self.lambda_rank_trajectory}
        return tuple(lv for lv, lam in lams.items() if lam > 0)

    def replace(self, **changes) -> LossConfig:
        return dataclasses.replace(self, **changes)


# ---- the loss terms ---------------------------------------------------------------------
def _deterministic(model: Recapa) -> bool:
    return model.config.dropout_rate == 0.0


def _rank_levels(loss_cfg: LossConfig, cfg) -> tuple[str, ...]:
    """The ranking levels the model can serve: the action level needs the action ->
    subgoal predictor, the trajectory level its encoder."""
    return tuple(
        lv
        for lv in loss_cfg.rank_levels
        if (lv == "action" and ("action", "subgoal") in cfg.prediction_pairs)
        or (lv == "trajectory" and "trajectory" in cfg.hpcc_levels)
    )


def _sinkhorn(loss_cfg: LossConfig, mu, nu, mu_w, nu_w, kind: str = "sinkhorn"):
    return alignment_divergence(
        kind,
        mu,
        nu,
        mu_w.astype(jnp.float32),
        nu_w.astype(jnp.float32),
        epsilon=loss_cfg.sinkhorn_epsilon,
        num_iters=loss_cfg.sinkhorn_iters,
    )


def _rank_action(loss_cfg: LossConfig, out: dict, batch: Batch):
    """sim(z_hat^s(candidate), the pooled text of the anchor's current subgoal) ranked."""
    idx = batch.subgoal_index[:, None, None]
    goal = jnp.take_along_axis(out["subgoal_text"], idx, axis=1)[:, 0]  # [B, d]
    sims = jnp.einsum("bcd,bd->bc", l2_normalize(out["rank_action_z"]), l2_normalize(goal))
    return candidate_ranking_loss(sims, out["rank_valid_action"], loss_cfg.rank_temperature)


def _bc_term(out: dict, batch: Batch):
    if "seq_logits" in out:  # every step of the sequence rows (episode memory)
        seq, a = batch.sequence, out["seq_logits"].shape[-1]
        return behaviour_cloning(
            out["seq_logits"].reshape(-1, a), seq.targets.reshape(-1), seq.valid.reshape(-1)
        )
    return behaviour_cloning(out["logits"], batch.label)


def _prediction_terms(loss_cfg: LossConfig, cfg, out: dict, batch: Batch, hard, terms, metrics):
    """``pred_<src>``: InfoNCE from each level's z_hat to the next level's detached z."""
    mask = distinct_anchor_mask(batch.episode, batch.step)
    for src, dst in cfg.prediction_pairs:
        terms[f"pred_{src}"], pm = info_nce(
            out["z_hat"][src],
            out["z"][dst],
            out["z_neg"].get(dst),
            batch.neg_valid.get(dst) if hard else None,
            temperature=loss_cfg.temperature,
            in_batch=loss_cfg.in_batch_negatives,
            in_batch_mask=mask,
            stop_gradient_targets=True,
        )
        metrics[f"pred_{src}_acc"] = pm["acc"]


def _align_term(loss_cfg: LossConfig, out: dict):
    """The mean divergence between the trajectory tokens and the prompt tokens."""
    if "traj_tokens" not in out:
        raise ValueError(
            f"LossConfig.alignment={loss_cfg.alignment!r} needs the trajectory level "
            "(ModelConfig.use_trajectory_level=True); use alignment='none'"
        )
    mu, nu = l2_normalize(out["traj_tokens"]), l2_normalize(out["prompt_tokens"])
    return jnp.mean(
        _sinkhorn(loss_cfg, mu, nu, out["traj_mask"], out["prompt_mask"], loss_cfg.alignment)
    )


def _subgoal_terms(loss_cfg: LossConfig, cfg, out: dict, batch: Batch, terms, metrics):
    reps = {"subgoal": out["z_align"]["subgoal"]}
    if loss_cfg.align_predicted_subgoal and ("action", "subgoal") in cfg.prediction_pairs:
        reps["subgoal_pred"] = out["z_hat"]["action"]
    for name, z in reps.items():
        terms[name], am = subgoal_alignment_loss(
            z,
            out["subgoal_text"],
            batch.subgoal_tokens,
            batch.num_subgoals,
            batch.subgoal_index,
            temperature=loss_cfg.subgoal_temperature,
            in_batch=loss_cfg.in_batch_negatives,
        )
        metrics[f"{name}_acc"] = am["acc"]


def _rank_trajectory(loss_cfg: LossConfig, out: dict, batch: Batch):
    """-S_eps(mu(candidate), nu) ranked, the expert first; with ``rank_prompts`` also the
    expert trajectory against other anchors' prompts (its own must win)."""
    tok = l2_normalize(out["rank_traj_tokens"])  # [B, C, Tc, d]
    mu_w, nu, nu_w = out["rank_traj_mask"], l2_normalize(out["prompt_tokens"]), out["prompt_mask"]
    div = _sinkhorn(loss_cfg, tok, nu[:, None], mu_w, nu_w[:, None])  # [B, C] (broadcast)
    scores, valid = -div, out["rank_valid_trajectory"]
    if loss_cfg.rank_prompts > 0:
        b = tok.shape[0]
        others = (jnp.arange(b)[:, None] + jnp.arange(1, loss_cfg.rank_prompts + 1)) % b  # [B, M]
        div_o = _sinkhorn(loss_cfg, tok[:, :1], nu[others], mu_w[:, :1], nu_w[others])  # [B, M]
        differs = jnp.any(batch.prompt_tokens[others] != batch.prompt_tokens[:, None], -1)
        scores = jnp.concatenate([scores, -div_o], axis=1)
        valid = jnp.concatenate([valid, differs], axis=1)
    return candidate_ranking_loss(scores, valid, loss_cfg.rank_trajectory_temperature)


def stage2_terms(
    params, model, loss_cfg: LossConfig, batch: Batch, key: jax.Array
) -> tuple[dict, dict]:
    """Unweighted stage-2 loss terms and metrics.

    Returns ({term: scalar}, {metric: scalar}); terms switched off are absent. Terms:
    ``bc``, ``pred_<level>`` (InfoNCE from <level> to the next enabled level),
    ``score_<level>``, ``align`` (Sinkhorn / KL), ``subgoal``, ``subgoal_pred``,
    ``rank_action``, ``rank_trajectory``.
    """
    m = as_model(model)
    cfg = m.config
    k_noise, k_drop = jax.random.split(key)
    with_score = loss_cfg.use_score and loss_cfg.lambda_score > 0
    hard = loss_cfg.use_prediction and loss_cfg.hard_negatives
    rank_levels = _rank_levels(loss_cfg, cfg)
    out = m.apply(
        params,
        batch,
        loss_cfg.sigmas,
        hard,
        with_score,
        _deterministic(m),
        loss_cfg.rank_candidates if rank_levels else 0,
        rank_levels,
        method=Recapa.train_forward,
        rngs={"noise": k_noise, "dropout": k_drop},
    )
    terms, metrics = {}, {}
    if loss_cfg.use_bc:
        terms["bc"], bc_m = _bc_term(out, batch)
        metrics["bc_acc"] = bc_m["acc"]
    if loss_cfg.use_prediction:
        _prediction_terms(loss_cfg, cfg, out, batch, hard, terms, metrics)
    if with_score:
        kw = dict(weighting=loss_cfg.score_weighting, reduction=loss_cfg.score_reduction)
        for lv, (pred, xi, sigma) in out["score"].items():
            terms[f"score_{lv}"] = dsm_loss(pred, xi, sigma, **kw)
    if loss_cfg.alignment != "none" and loss_cfg.lambda_sinkhorn > 0:
        terms["align"] = _align_term(loss_cfg, out)
    if loss_cfg.use_subgoal_alignment and "subgoal" in cfg.hpcc_levels:
        _subgoal_terms(loss_cfg, cfg, out, batch, terms, metrics)
    if "rank_action_z" in out:
        terms["rank_action"], rm_ = _rank_action(loss_cfg, out, batch)
        metrics["rank_action_acc"] = rm_["acc"]
    if "rank_traj_tokens" in out:
        terms["rank_trajectory"], rm_ = _rank_trajectory(loss_cfg, out, batch)
        metrics["rank_trajectory_acc"] = rm_["acc"]
    return terms, metrics


def stage2_weights(loss_cfg: LossConfig) -> dict:
    """Weight of each stage-2 term by its name prefix."""
    return {
        "bc": loss_cfg.lambda_bc,
        "pred": loss_cfg.lambda_pred,
        "score": loss_cfg.lambda_score,
        "align": loss_cfg.lambda_sinkhorn,
        "subgoal": loss_cfg.lambda_subgoal,
        "rank_action": loss_cfg.lambda_rank_action,
        "rank_trajectory": loss_cfg.lambda_rank_trajectory,
    }


def weighted_total(terms: dict, weights: dict) -> jnp.ndarray:
    weight = lambda name: weights[name] if name in weights else weights[name.split("_")[0]]
    return sum((weight(n) * v for n, v in terms.items()), jnp.zeros((), jnp.float32))


def stage1_terms(
    params, model, loss_cfg: LossConfig, batch: Batch, key: jax.Array
) -> tuple[dict, dict]:
    """Stage-1 contrastive terms ``contrast_<level>`` for every encoder level."""
    m = as_model(model)
    out = m.apply(
        params, batch, _deterministic(m), method=Recapa.pretrain_forward, rngs={"dropout": key}
    )
    mask = batch.episode[:, None] != batch.episode[None, :]  # other episodes only
    terms, metrics = {}, {}
    for lv, (anchor, positive, negatives) in out.items():
        loss, cm = info_nce(
            anchor,
            positive,
            negatives if loss_cfg.hard_negatives else None,
            batch.neg_valid[lv] if loss_cfg.hard_negatives else None,
            temperature=loss_cfg.temperature,
            in_batch=loss_cfg.in_batch_negatives,
            in_batch_mask=mask,
            stop_gradient_targets=False,
        )
        terms[f"contrast_{lv}"] = loss
        metrics[f"contrast_{lv}_acc"] = cm["acc"]
    return terms, metrics


def total_loss(
    params, model, loss_cfg: LossConfig, batch: Batch, key: jax.Array, stage: int = 2
) -> tuple[jnp.ndarray, dict]:
    """(L_total scalar, metrics with every unweighted term and ``loss``) for stage 1 or 2."""
    if stage == 1:
        terms, metrics = stage1_terms(params, model, loss_cfg, batch, key)
        total = weighted_total(terms, {"contrast": 1.0})
    elif stage == 2:
        terms, metrics = stage2_terms(params, model, loss_cfg, batch, key)
        total = weighted_total(terms, stage2_weights(loss_cfg))
    else:
        raise ValueError(f"stage must be 1 or 2, got {stage}")
    return total, {"loss": total, **terms, **metrics}
