"""The composed ReCAPA model and the pure functions the training and inference call.

Module tree (top-level names are the parameter groups that can be frozen)::

    text_encoder        prompt and subgoal tokens -> per-token embeddings (nu) + pooled (p)
    action_encoder      causal decoder over the action-level window -> z^a, policy feature
    action_head         MLP, policy feature -> action logits
    subgoal_encoder     subgoal-level window -> z^s                     (use_subgoal_level)
    trajectory_encoder  whole (capped) prefix -> z^t, trajectory tokens (use_trajectory_level)
    action_predictor    z^a hidden states -> z_hat of the next enabled level
    subgoal_predictor   z^s hidden states -> z_hat^t
    score_action, score_subgoal   score fields s_psi(z^l, p)

Windows are :class:`recapa_jax.models.types.Window` pytrees (right-aligned, last entry =
the current step t). The pure functions below (``model``: a :class:`ModelConfig`, or a
:class:`Recapa` with a custom text encoder) accept any number of leading batch dims,
none included, so they can be vmapped over environments inside a jitted rollout.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from recapa_jax.models.action_head import ActionHead, ForwardHead
from recapa_jax.models.config import ModelConfig
from recapa_jax.models.goal_readout import GoalReadout
from recapa_jax.models.level_encoders import ActionLevelEncoder, LevelOutput, WindowEncoder
from recapa_jax.models.memory import EpisodeMemory, initial_state
from recapa_jax.models.obs_encoder import make_obs_encoder
from recapa_jax.models.predictors import CrossLevelPredictor
from recapa_jax.models.score_field import ScoreField, perturb
from recapa_jax.models.text_encoder import TextOutput, make_text_encoder
from recapa_jax.models.transformer import l2_normalize
from recapa_jax.models.types import Batch, Window, zero_batch


class Recapa(nn.Module):
    """ReCAPA's networks. Use through :func:`init_params` and the pure functions below.

    ``text_factory(config) -> nn.Module`` replaces the text encoder (e.g. a frozen
    pretrained one); it must follow :mod:`recapa_jax.models.text_encoder`'s interface.
    """

    config: ModelConfig
    text_factory: Callable[[ModelConfig], nn.Module] | None = None

    def setup(self):
        cfg = self.config
        make = {  # every module ModelConfig.module_names() may list
            "text_encoder": lambda: (self.text_factory or make_text_encoder)(cfg),
            "prompt_token_encoder": lambda: make_text_encoder(cfg),
            "action_encoder": lambda: ActionLevelEncoder(cfg),
            "action_head": lambda: ActionHead(cfg),
            "action_predictor": lambda: CrossLevelPredictor(cfg),
            "score_action": lambda: ScoreField(cfg),
            "subgoal_encoder": lambda: WindowEncoder(
                cfg, cfg.subgoal_window_len, cfg.subgoal_layers
            ),
            "subgoal_predictor": lambda: CrossLevelPredictor(cfg),
            "score_subgoal": lambda: ScoreField(cfg),
            "trajectory_encoder": lambda: WindowEncoder(
                cfg, cfg.trajectory_window, cfg.trajectory_layers, with_tokens=True
            ),
            "step_features": lambda: make_obs_encoder(cfg),
            "memory": lambda: EpisodeMemory(cfg),
            "goal_readout": lambda: GoalReadout(cfg),
            "forward_head": lambda: ForwardHead(cfg),
        }
        for name in cfg.module_names():
            setattr(self, name, make[name]())

    # ---- building blocks ------------------------------------------------------------
    def encode_text(self, tokens, deterministic: bool = True) -> TextOutput:
        """tokens [..., L] int32 (0 = pad) -> TextOutput([..., L, d], [..., L], [..., d])."""
        return self.text_encoder(tokens, deterministic=deterministic)

    def prompt_nu(self, tokens, deterministic: bool = True):
        """The trajectory tier's prompt tokens nu: tokens [..., Lp] -> ([..., Lp, d], mask),
        from the encoder ``ModelConfig.prompt_tokens`` names (``config.CHOICES`` says why)."""
        mode = self.config.prompt_tokens
        if mode == "frozen" and "trajectory" in self.config.hpcc_levels:
            out = self.prompt_token_encoder(tokens, deterministic=True)
        else:
            out = self.encode_text(tokens, deterministic)
        tok = out.tokens if mode == "trainable" else jax.lax.stop_gradient(out.tokens)
        return tok, out.mask

    def encoder(self, level: str):
        """The window encoder of ``level`` ("action", "subgoal", "trajectory")."""
        if level in self.config.encoder_levels:
            return getattr(self, f"{level}_encoder")
        raise ValueError(
            f"level {level!r} has no encoder in this configuration "
            f"(enabled levels: {self.config.hpcc_levels})"
        )

    def embed_obs(self, level: str, obs, cond=None):
        """obs [..., O] -> level ``level``'s observation embeddings [..., d] (the shared
        ones under ``step_features="shared"``); cond [..., d] the pooled prompt
        embedding (read by the FiLM grid encoder; broadcast over the obs' leading dims)."""
        if self.config.step_features == "shared":
            return self.step_features(obs, cond)
        return self.encoder(level).embed_obs(obs, cond)

    def encode(
        self, level: str, window: Window, deterministic: bool = True, obs_emb=None, cond=None
    ) -> LevelOutput:
        """Encode a window at ``level``; ``obs_emb`` [..., L, d] (:meth:`embed_obs` of
        the window's observations) replaces ``window.obs`` when given; else they are
        embedded with ``cond`` [..., 1, d] (the pooled prompt)."""
        if obs_emb is None:
            obs_emb = self.embed_obs(level, window.obs, cond)
        return self.encoder(level)(
            window.obs, window.actions, window.valid, deterministic, obs_emb=obs_emb
        )

    def encode_variants(
        self,
        level: str,
        window: Window,
        groups: dict,
        deterministic: bool = True,
        obs_emb=None,
        cond=None,
    ) -> tuple[LevelOutput, dict]:
        """The window and named groups of copies of it with other actions.

        window [B..., L]; groups {name: (actions [B..., n, L], suffix)}: each copy differs
        from the window in its last ``suffix`` steps at most. One encoder pass (see
        :meth:`~recapa_jax.models.level_encoders.WindowEncoder.variants`) ->
        (LevelOutput of the window, {name: LevelOutput [B..., n, ...]}).
        """
        enc = self.encoder(level)
        if obs_emb is None:
            obs_emb = self.embed_obs(level, window.obs, cond)
        if not groups:
            return self.encode(level, window, deterministic, obs_emb), {}
        acts = jnp.concatenate([a for a, _ in groups.values()], axis=-2)
        suffix = max(sfx for _, sfx in groups.values())
        base, copies = enc.variants(
            obs_emb, window.actions, window.valid, acts, suffix, deterministic
        )
        out, start, axis = {}, 0, window.actions.ndim - 1  # the copy axis
        for name, (a, _) in groups.items():
            n = a.shape[-2]
            out[name] = jax.tree.map(
                lambda x, i=start, j=start + n: jax.lax.slice_in_dim(x, i, j, axis=axis), copies
            )
            start += n
        return base, out

    def encode_candidates(self, level: str, emb: Window, candidates) -> LevelOutput:
        """The carried window emb [..., L] (``obs`` = embeddings) once per candidate a_t
        (candidates [..., K] int32) -> LevelOutput [..., K, ...]."""
        acts = candidate_actions(emb.actions, candidates)
        return self.encode_variants(level, emb, {"c": (acts, 1)}, obs_emb=emb.obs)[1]["c"]

    def negative_suffix(self, level: str) -> int:
        """Trailing steps of a ``level`` window that a hard negative may change: the
        negatives corrupt the action-level window and are spliced in at its steps."""
        cfg = self.config
        stride = cfg.subgoal_stride if level == "subgoal" else 1
        return min(cfg.window_lens[level], -(-cfg.action_window_len // stride))

    def logits(self, policy_feature, task=None):
        """policy_feature [..., d], task [..., 2d] | None -> action logits [..., A]."""
        if self.config.condition_on_task and task is None:
            raise ValueError("condition_on_task=True: the action head needs the task feature")
        return self.action_head(policy_feature, task if self.config.condition_on_task else None)

    def forward_logits(self, policy_feature, task, candidates, cand_logits):
        """policy_feature [..., d], task [..., 2d] | None, candidates [..., K] and their
        policy logits [..., K] -> :class:`~recapa_jax.models.action_head.ForwardHead`
        logits [..., K, H]."""
        if not self.config.forward_head:
            raise ValueError("ModelConfig.forward_head=False: this model has no forward head")
        return self.forward_head(
            policy_feature, task if self.config.condition_on_task else None, candidates, cand_logits
        )

    def sequence_logits(self, seq, deterministic: bool = True):
        """Logits at every step of packed episode rows (``ModelConfig.memory``):
        :class:`~recapa_jax.data.sequences.SequenceBatch` [Br, R] -> [Br, R, A]."""
        det = deterministic
        rows = jnp.arange(seq.slot.shape[0])[:, None]
        p = self.encode_text(seq.prompt_tokens, det).pooled[rows, seq.slot]  # [Br, R, d]
        g = self.encode_text(seq.subgoal_tokens, det).pooled[rows, seq.slot, seq.subgoal_index]
        h = self.memory.sequence(self.embed_obs("action", seq.obs, p), seq.start)
        return self.logits(self.with_goal_readout(h, seq.obs, g), self.task_feature(p, g))

    def with_goal_readout(self, feature, obs, subgoal_pooled):
        """The policy feature [..., d] plus, under ``ModelConfig.goal_readout``, the
        current subgoal's look-up in the observation obs [..., O] at the same step."""
        if not self.config.goal_readout:
            return feature
        return feature + self.goal_readout(obs, l2_normalize(subgoal_pooled))

    def task_feature(self, prompt_pooled, subgoal_pooled):
        """[..., d], [..., d] -> [..., 2d]: unit-norm prompt and current-subgoal embeddings."""
        return jnp.concatenate([l2_normalize(prompt_pooled), l2_normalize(subgoal_pooled)], -1)

    def task_or_none(self, prompt_pooled, subgoal_pooled):
        """:meth:`task_feature` if the head reads the task (``condition_on_task``), else None."""
        if self.config.condition_on_task:
            return self.task_feature(prompt_pooled, subgoal_pooled)
        return None

    def predict(self, src: str, hidden, mask, deterministic: bool = True):
        """Level-``src`` hidden states [..., N, d], mask [..., N] -> z_hat^{l+1} [..., d]."""
        if self.config.stop_gradient_between_levels:
            hidden = jax.lax.stop_gradient(hidden)
        if src in [s for s, _ in self.config.prediction_pairs]:
            return getattr(self, f"{src}_predictor")(hidden, mask, deterministic)
        raise ValueError(
            f"no predictor from level {src!r} (prediction pairs: {self.config.prediction_pairs})"
        )

    def score(self, level: str, z, p, sigma):
        """s_psi(z, p; sigma): z [..., d], p [..., d], sigma [...] -> [..., d]."""
        if level in self.config.score_levels:
            return getattr(self, f"score_{level}")(z, p, sigma)
        raise ValueError(f"no score field at level {level!r} (levels {self.config.score_levels})")

    # ---- whole forward passes --------------------------------------------------------
    def init_all(self, batch: Batch):
        """Touches every submodule once (used by :func:`init_params`)."""
        cfg = self.config
        text = self.encode_text(batch.prompt_tokens)
        self.prompt_nu(batch.prompt_tokens)
        cond = text.pooled[..., None, :]
        out = {"text": text.pooled, "action": self.encode("action", batch.action, cond=cond)}
        if cfg.memory != "none":
            b = batch.label.shape[0]
            self.memory.sequence(jnp.zeros((b, 1, cfg.d_model)), jnp.ones((b, 1), bool))
        task = self.task_feature(text.pooled, text.pooled)
        feature = self.with_goal_readout(
            out["action"].policy, batch.action.obs[..., -1, :], text.pooled
        )
        _ = self.logits(feature, task)
        if cfg.forward_head:
            c = batch.label[..., None]
            self.forward_logits(out["action"].policy, task, c, jnp.zeros(c.shape))
        for lv in ("subgoal", "trajectory"):
            if lv in cfg.hpcc_levels:
                out[lv] = self.encode(lv, getattr(batch, lv), cond=cond)
        for src, _ in cfg.prediction_pairs:
            self.predict(src, out[src].hidden, out[src].mask)
        sigma = jnp.ones(text.pooled.shape[:-1])
        for lv in cfg.score_levels:
            self.score(lv, out[lv].z, text.pooled, sigma)
        return text.pooled

    def train_forward(
        self,
        batch: Batch,
        sigmas: tuple[float, ...] = (0.1,),
        hard_negatives: bool = True,
        with_score: bool = True,
        deterministic: bool = True,
        rank_k: int = 0,
        rank_levels: tuple[str, ...] = (),
    ) -> dict:
        """Stage-2 forward pass over a :class:`Batch` of B anchors.

        Uses the ``noise`` rng (score-field perturbations) and ``dropout`` when not
        deterministic. Returns a dict (absent keys: the level or term is switched off):

        - ``logits``        [B, A]   action logits for a_t (from the window without a_t)
        - ``z``             {level: [B, d]}      z^l of each encoder level (raw, unnormalised)
        - ``z_hat``         {src: [B, d]}        prediction of the next enabled level from src
        - ``z_neg``         {level: [B, N, d]}   stop_gradient encodings of the hard-negative
                                                 windows at each prediction-target level
        - ``score``         {level: (pred [B, d], noise [B, d], sigma [B])}
        - ``traj_tokens``   [B, Tc, d], ``traj_mask`` [B, Tc]   (trajectory level)
        - ``prompt_tokens`` [B, Lp, d], ``prompt_mask`` [B, Lp], ``p`` [B, d]
          (``prompt_tokens`` is nu, see :meth:`prompt_nu`)
        - ``subgoal_text``  [B, S, d]  pooled embeddings of the episode's subgoal texts
        - ``z_align``       {"subgoal": [B, d]} z^s of the window in the subgoal tier's
                            inference mode (a_t unknown, ``subgoal_window_mode="current"``)
        - ``rank``          (``rank_k`` > 0) candidates for the ranking losses: column 0
                            the expert a_t, then the policy's top-``rank_k`` other actions
                            (stop-gradient logits), then the hard negatives:
                            ``rank_valid`` [B, C], ``rank_action_z`` [B, C, d] (z_hat^s of
                            each candidate window, "action" in ``rank_levels``) and
                            ``rank_traj_tokens`` [B, C, Tc, d], ``rank_traj_mask``
                            [B, C, Tc] ("trajectory" in ``rank_levels``)
        """
        cfg = self.config
        det = deterministic
        out: dict = {"z": {}, "z_hat": {}, "z_neg": {}, "score": {}, "z_align": {}}
        prompt = self.encode_text(batch.prompt_tokens, det)
        nu, nu_mask = self.prompt_nu(batch.prompt_tokens, det)
        out.update(prompt_tokens=nu, prompt_mask=nu_mask, p=prompt.pooled)
        out["subgoal_text"] = self.encode_text(batch.subgoal_tokens, det).pooled
        cond = prompt.pooled[:, None, :]
        emb = {lv: self.embed_obs(lv, getattr(batch, lv).obs, cond) for lv in cfg.encoder_levels}
        enc = {"action": self.encode("action", batch.action, det, emb["action"])}
        out.update(self._train_logits(batch, enc["action"].policy, out, det))
        rank = rank_k > 0 and bool(rank_levels)
        if rank:
            out.update(self._rank_candidates(batch, out["logits"], rank_k, rank_levels, emb, det))
        targets = {dst for _, dst in cfg.prediction_pairs} if hard_negatives else set()
        for lv in ("subgoal", "trajectory"):
            if lv in cfg.hpcc_levels:
                rank_lv = rank and lv == "trajectory" and lv in rank_levels
                enc[lv] = self._encode_upper(lv, batch, emb[lv], lv in targets, rank_lv, out, det)
        out["z"].update({lv: o.z for lv, o in enc.items()})
        if "trajectory" in enc:
            out.update(traj_tokens=enc["trajectory"].tokens, traj_mask=enc["trajectory"].mask)
        for src, _ in cfg.prediction_pairs:
            out["z_hat"][src] = self.predict(src, enc[src].hidden, enc[src].mask, det)
        if with_score and cfg.score_levels:
            sig = jnp.asarray(sigmas, jnp.float32)
            p = l2_normalize(prompt.pooled)
            for lv in cfg.score_levels:
                z_noisy, xi, sigma = perturb(self.make_rng("noise"), l2_normalize(enc[lv].z), sig)
                out["score"][lv] = (self.score(lv, z_noisy, p, sigma), xi, sigma)
        out.pop("rank_actions", None)
        return out

    def _train_logits(self, batch: Batch, policy, out, det) -> dict:
        """:meth:`train_forward`'s ``logits`` [B, A] (and ``seq_logits`` [Br, R, A] under
        ``ModelConfig.memory``: behaviour cloning on every step of the rows)."""
        if self.config.memory == "none":
            sub = out["subgoal_text"]
            current = jnp.take_along_axis(sub, batch.subgoal_index[:, None, None], axis=1)[:, 0]
            feature = self.with_goal_readout(policy, batch.action.obs[:, -1], current)
            return {"logits": self.logits(feature, self.task_feature(out["p"], current))}
        if batch.sequence is None:
            raise ValueError("ModelConfig.memory needs batches with sequences (sequence rows)")
        seq = self.sequence_logits(batch.sequence, det)
        return {"seq_logits": seq, "logits": seq.reshape(-1, seq.shape[-1])[batch.seq_pos]}

    def _encode_upper(self, lv, batch: Batch, emb, target: bool, rank: bool, out, det):
        """:meth:`train_forward`'s pass over the ``lv`` ("subgoal" / "trajectory") window
        and its copies (hard negatives, the alignment's masked a_t, ranking candidates) in
        one encoder call; fills ``out`` and returns the window's LevelOutput."""
        cfg = self.config
        window, groups = getattr(batch, lv), {}
        n_neg = batch.negatives[lv].shape[1] if target else 0
        if n_neg:
            groups["neg"] = (batch.negatives[lv], self.negative_suffix(lv))
        if lv == "subgoal" and cfg.subgoal_window_mode == "current":
            masked = mask_last_action(window, cfg.unknown_action)
            groups["align"] = (masked.actions[:, None], 1)
        if rank:
            groups["rank"] = self._rank_actions(batch, lv, out["rank_actions"])
        shared = "rank" in groups and n_neg > 0  # the ranking copies end with them
        if shared:
            del groups["neg"]
        base, copies = self.encode_variants(lv, window, groups, det, emb)
        if target:
            if shared:
                z_neg = copies["rank"].z[:, -n_neg:]
            elif n_neg:
                z_neg = copies["neg"].z
            else:  # no hard negatives in this batch
                z_neg = jnp.zeros((window.actions.shape[0], 0, cfg.d_model))
            out["z_neg"][lv] = jax.lax.stop_gradient(z_neg)
        if lv == "subgoal":
            out["z_align"]["subgoal"] = copies["align"].z[:, 0] if "align" in copies else base.z
        if "rank" in copies:
            out["rank_traj_tokens"] = copies["rank"].tokens
            out["rank_traj_mask"] = copies["rank"].mask
        return base

    def _rank_actions(self, batch: Batch, level: str, actions) -> tuple[jnp.ndarray, int]:
        """The ranking candidates of ``level`` as copies of its window: candidate a_t
        (``actions`` [B, 1 + k]) in the last step, then the level's hard negatives.
        -> (actions [B, C, L], suffix)."""
        window = getattr(batch, level)
        acts = candidate_actions(window.actions, actions)
        neg = batch.negatives.get(level)
        if neg is None or not neg.shape[1]:
            return acts, 1
        return jnp.concatenate([acts, neg], axis=1), self.negative_suffix(level)

    def _rank_candidates(self, batch: Batch, logits, rank_k: int, levels, emb, det: bool) -> dict:
        """Candidates of the ranking losses (see :meth:`train_forward`): the action
        level's predicted subgoals here, the trajectory tokens with that level's pass."""
        b = batch.label.shape[0]
        top = jax.lax.top_k(jax.lax.stop_gradient(logits), rank_k)[1]  # [B, k]
        actions = jnp.concatenate([batch.label[:, None], top], axis=1)  # [B, 1 + k]
        valid = jnp.concatenate([jnp.ones((b, 1), bool), top != batch.label[:, None]], axis=1)
        out = {"rank_actions": actions}
        for lv in levels:
            nv = batch.neg_valid.get(lv)
            has_neg = nv is not None and nv.shape[1] > 0
            out[f"rank_valid_{lv}"] = jnp.concatenate([valid, nv], 1) if has_neg else valid
        if "action" in levels:
            groups = {"rank": self._rank_actions(batch, "action", actions)}
            _, copies = self.encode_variants("action", batch.action, groups, det, emb["action"])
            o = copies["rank"]
            out["rank_action_z"] = self.predict("action", o.hidden, o.mask, det)
        return out

    def pretrain_forward(self, batch: Batch, deterministic: bool = True) -> dict:
        """Stage-1 forward pass: window encoders on anchor, positive and hard negatives.

        Returns {level: (z_anchor [B, d], z_positive [B, d], z_negatives [B, N, d])} for
        every encoder level (all with gradient: same-level contrastive pre-training).
        """
        if batch.positive is None:
            raise ValueError("stage-1 batches need positives: build with with_positive=True")
        out = {}
        cond = self.encode_text(batch.prompt_tokens, deterministic).pooled[:, None, :]
        for lv in self.config.encoder_levels:
            anchor, positive = getattr(batch, lv), getattr(batch.positive, lv)
            groups = {"neg": (batch.negatives[lv], self.negative_suffix(lv))}
            base, copies = self.encode_variants(lv, anchor, groups, deterministic, cond=cond)
            z_pos = self.encode(lv, positive, deterministic, cond=cond).z
            out[lv] = (base.z, z_pos, copies["neg"].z)
        return out


def mask_last_action(window: Window, unknown_action: int) -> Window:
    """The window with its last action (a_t) replaced by ``unknown_action``: the mode in
    which the subgoal tier sees the window at step t, before a_t is chosen."""
    return window.replace(actions=window.actions.at[..., -1].set(unknown_action))


# ---- pure functions ----------------------------------------------------------------
def as_model(model: ModelConfig | Recapa) -> Recapa:
    """A :class:`Recapa` module from a config (or the module itself)."""
    if isinstance(model, Recapa):
        return model
    if isinstance(model, ModelConfig):
        return Recapa(model)
    raise TypeError(f"expected a ModelConfig or a Recapa module, got {type(model).__name__}")


def init_params(key: jax.Array, model: ModelConfig | Recapa) -> dict:
    """Fresh parameters ``{"params": {module_name: ...}}``."""
    m = as_model(model)
    return m.init({"params": key}, zero_batch(m.config), method=Recapa.init_all)


def _apply(params, model, method, *args, **kwargs):
    return as_model(model).apply(params, *args, method=method, **kwargs)


def embed_window(params, model, level: str, window: Window, prompt_tokens=None) -> Window:
    """The window with its observations [..., L, O] replaced by level ``level``'s
    observation embeddings [..., L, d] (what the per-step functions below read).
    prompt_tokens [..., Lp]: the task, which the FiLM grid encoder reads (required there)."""

    def f(m, o, tok):
        cond = None if tok is None else m.encode_text(tok).pooled[..., None, :]
        return m.embed_obs(level, o, cond)

    return window.replace(obs=_apply(params, model, f, window.obs, prompt_tokens))


def action_logits(
    params, model, window: Window, prompt_tokens=None, subgoal_tokens=None, memory=None
) -> jnp.ndarray:
    """Action logits for the current step t.

    window: action-level Window [..., Wa] ending at t; its last action entry (a_t) is
    ignored (the policy token of step t sees o_t and every earlier step, not a_t).
    prompt_tokens [..., Lp], subgoal_tokens [..., Ls] (the current subgoal's text):
    required when ``condition_on_task`` (the default). memory [..., d]: the episode
    memory after step t (:func:`episode_memory`), required under ``ModelConfig.memory``
    (then the window is not read). Returns [..., A].
    """
    return head_logits(
        params, model, *policy_state(params, model, window, prompt_tokens, subgoal_tokens, memory)
    )


def policy_state(
    params, model, window: Window, prompt_tokens=None, subgoal_tokens=None, memory=None
):
    """What the action head reads at step t (arguments: :func:`action_logits`) ->
    (policy feature [..., d], prompt_pooled [..., d] | None, goal_pooled [..., d] | None):
    the episode memory or the action encoder's feature, and the pooled task texts."""
    m = as_model(model)
    p = g = None
    if m.config.condition_on_task or m.config.memory != "none":
        if prompt_tokens is None or subgoal_tokens is None:
            raise ValueError(
                "the action head reads the task: action_logits needs prompt_tokens and "
                "subgoal_tokens (the current subgoal's text)"
            )
        p, g = text_pooled(params, m, prompt_tokens), text_pooled(params, m, subgoal_tokens)
    if m.config.memory != "none":
        if memory is None:
            raise ValueError("ModelConfig.memory: action_logits needs the episode memory")
        feature = memory
    else:
        feature = policy_feature(
            params, m, embed_window(params, m, "action", window, prompt_tokens)
        )
    return goal_readout(params, m, feature, window.obs[..., -1, :], g), p, g


def goal_readout(params, model, feature, obs, goal_pooled) -> jnp.ndarray:
    """The policy feature [..., d] with the current subgoal's look-up in the step's raw
    observation obs [..., O] added (``ModelConfig.goal_readout``; else ``feature``)."""
    return _apply(params, model, lambda m, *a: m.with_goal_readout(*a), feature, obs, goal_pooled)


def predict_subgoal(
    params, model, window: Window, candidates: jnp.ndarray, prompt_tokens=None
) -> jnp.ndarray:
    """Predicted subgoal representation z_hat^s for candidate actions at step t.

    window: action-level Window [..., Wa] ending at t (last action entry is replaced);
    candidates [..., K] int32. Returns unit-norm z_hat^s [..., K, d], comparable with
    :func:`subgoal_text_embeddings` by a dot product.
    """
    m = as_model(model)
    if ("action", "subgoal") not in m.config.prediction_pairs:
        raise ValueError(
            "predict_subgoal needs the action -> subgoal predictor (use_action_level and "
            f"use_subgoal_level on); prediction pairs are {m.config.prediction_pairs}"
        )
    emb = embed_window(params, m, "action", window, prompt_tokens)
    return candidate_subgoal_predictions(params, m, emb, candidates)


def subgoal_text_embeddings(params, model, subgoal_tokens: jnp.ndarray) -> jnp.ndarray:
    """subgoal_tokens [..., S, Ls] int32 (0 = pad) -> unit-norm embeddings [..., S, d]."""
    return l2_normalize(text_pooled(params, model, subgoal_tokens))


def subgoal_representation(params, model, window: Window, prompt_tokens=None) -> jnp.ndarray:
    """Subgoal-level Window [..., Ns] (state-action pairs ending at t) -> unit-norm z^s [..., d]."""
    emb = embed_window(params, model, "subgoal", window, prompt_tokens)
    return subgoal_representation_emb(params, model, emb)


def trajectory_tokens(
    params, model, window: Window, prompt_tokens=None
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Per-step trajectory tokens, the distribution mu of the Sinkhorn alignment.

    window: trajectory Window [..., Tc] (the prefix up to t, right-aligned).
    Returns (unit-norm tokens [..., Tc, d], weights [..., Tc] float32, 0 = padding).
    """
    emb = embed_window(params, model, "trajectory", window, prompt_tokens)
    tok = _encode_emb(params, model, "trajectory", emb).tokens
    return l2_normalize(tok), window.valid.astype(jnp.float32)


def prompt_tokens(params, model, tokens: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Prompt token embeddings, the distribution nu of the Sinkhorn alignment.

    tokens [..., Lp] int32 (0 = pad) -> (unit-norm [..., Lp, d], weights [..., Lp] float32).
    """
    tok = _apply(params, model, lambda m, t: m.prompt_nu(t)[0], tokens)
    return l2_normalize(tok), (tokens > 0).astype(jnp.float32)


# ---- the rollout's per-step functions: encodings carried, windows as views -----------
def step_embeddings(params, model, obs: jnp.ndarray, cond=None) -> dict:
    """One step's observation embedding at every encoder level: obs [..., O], cond
    [..., d] (the pooled prompt, :func:`text_pooled`) -> {level: [..., d]}. The rollout
    carries windows of these (``Window.obs`` = the embeddings) instead of re-encoding each
    observation once per window and step; shared step features are computed once."""
    m = as_model(model)
    levels = m.config.encoder_levels

    def f(mod, o, c):
        if m.config.step_features == "shared":
            return dict.fromkeys(levels, mod.embed_obs("action", o, c))
        return {lv: mod.embed_obs(lv, o, c) for lv in levels}

    return _apply(params, m, f, obs, cond)


def text_pooled(params, model, tokens: jnp.ndarray) -> jnp.ndarray:
    """tokens [..., L] int32 -> the text encoder's pooled embedding [..., d] (raw: the
    action head's task feature normalises it; compute once per episode)."""
    return _apply(params, model, lambda m, t: m.encode_text(t).pooled, tokens)


def _encode_emb(params, model, level: str, emb: Window) -> LevelOutput:
    """:meth:`Recapa.encode` of a carried window (``obs`` = that level's embeddings)."""
    return _apply(params, model, lambda m, w: m.encode(level, w, obs_emb=w.obs), emb)


def policy_feature(params, model, action_emb: Window) -> jnp.ndarray:
    """The action encoder's policy feature [..., d] of a carried action-level window
    [..., Wa] (``obs`` = that level's embeddings)."""
    return _encode_emb(params, model, "action", action_emb).policy


def head_logits(params, model, feature, prompt_pooled=None, goal_pooled=None) -> jnp.ndarray:
    """The action head on a policy feature [..., d] (the action encoder's or the episode
    memory's) with prompt_pooled and goal_pooled [..., d] (:func:`text_pooled`) -> logits
    [..., A]."""

    def f(m, h, p, g):
        return m.logits(h, m.task_or_none(p, g))

    return _apply(params, model, f, feature, prompt_pooled, goal_pooled)


def forward_logits(
    params, model, feature, prompt_pooled, goal_pooled, candidates, cand_logits
) -> jnp.ndarray:
    """The forward head (``ModelConfig.forward_head``) on :func:`policy_state`'s output:
    candidates [..., K] with their policy logits [..., K] -> logits [..., K, H] of "a
    subgoal is complete within h + 1 steps of taking the candidate"."""

    def f(m, h, p, g, c, z):
        return m.forward_logits(h, m.task_or_none(p, g), c, z)

    c = candidates.astype(jnp.int32)
    return _apply(params, model, f, feature, prompt_pooled, goal_pooled, c, cand_logits)


def forward_progress(*args) -> jnp.ndarray:
    """The action tier's forward score (``CorrectionConfig.action_score="forward"``):
    the mean over h of :func:`forward_logits`' (same arguments) completion
    probabilities, [..., K] in [0, 1] (H + 1 minus the expected capped steps to
    completion, over H)."""
    logits = forward_logits(*args)
    return jax.nn.sigmoid(logits).mean(-1)


def candidate_subgoal_predictions(params, model, action_emb: Window, candidates) -> jnp.ndarray:
    """:func:`predict_subgoal` from carried encodings, the K candidates sharing the
    window's earlier steps (each costs its own last step): action_emb [..., Wa] (``obs``
    = embeddings), candidates [..., K] int32 -> unit-norm z_hat^s [..., K, d]."""

    def f(m, w, c):
        o = m.encode_candidates("action", w, c)
        return l2_normalize(m.predict("action", o.hidden, o.mask))

    return _apply(params, model, f, action_emb, candidates.astype(jnp.int32))


def subgoal_representation_emb(params, model, subgoal_emb: Window) -> jnp.ndarray:
    """:func:`subgoal_representation` from carried encodings (``obs`` = embeddings)."""
    return l2_normalize(_encode_emb(params, model, "subgoal", subgoal_emb).z)


def candidate_trajectory_tokens(params, model, traj_emb: Window, candidates):
    """The trajectory tokens mu of the window once per candidate a_t, from carried
    encodings: traj_emb [..., Tc] (``obs`` = embeddings), candidates [..., K] ->
    (unit-norm tokens [..., K, Tc, d], weights [..., K, Tc] float32). Under causal
    window attention the candidates share the window's earlier tokens exactly."""

    def f(m, w, c):
        o = m.encode_candidates("trajectory", w, c)
        return o.tokens, o.mask

    tok, mask = _apply(params, model, f, traj_emb, candidates.astype(jnp.int32))
    return l2_normalize(tok), mask.astype(jnp.float32)


def candidate_actions(actions: jnp.ndarray, candidates: jnp.ndarray) -> jnp.ndarray:
    """actions [..., L], candidates [..., K] -> [..., K, L] with the last step replaced."""
    k = candidates.shape[-1]
    tiled = jnp.broadcast_to(actions[..., None, :], (*actions.shape[:-1], k, actions.shape[-1]))
    return tiled.at[..., -1].set(candidates)


# ---- the episode memory (ModelConfig.memory) ------------------------------------------
def memory_initial(model, batch_shape: tuple = ()):
    """The memory state before an episode's first step (:func:`memory.initial_state`)."""
    return initial_state(as_model(model).config, batch_shape)


def memory_step(params, model, state, obs_emb):
    """One memory step (the rollout): state (:func:`memory_initial`), obs_emb [..., d]
    (the action level's step embedding) -> (new state, memory h_t [..., d])."""
    return _apply(params, model, lambda m, s, o: m.memory.step(s, o), state, obs_emb)


@functools.lru_cache(maxsize=16)
def _memory_runner(m: Recapa):
    """One jitted sequence pass per model (the validations of a run reuse it)."""

    @jax.jit
    def run(params, obs, valid, prompt):
        start = jnp.zeros_like(valid).at[:, 0].set(True)

        def f(mod, o, s, tok):
            emb = mod.embed_obs("action", o, mod.encode_text(tok).pooled[:, None, :])
            return mod.memory.sequence(emb, s)

        h = _apply(params, m, f, obs.astype(jnp.float32), start, prompt)
        return jnp.where(valid[..., None], h, 0.0)

    return run


def episode_memory(params, model, episodes, chunk: int = 32) -> jnp.ndarray:
    """The memory after every step of every episode (for the offline evaluations, the
    calibration and the probes): :class:`~recapa_jax.episodes.Episodes` [E, T] ->
    h [E, T, d] (zeros where not valid). Each episode is one row of the sequence pass."""
    run = _memory_runner(as_model(model))
    fields = (episodes.obs, episodes.valid, episodes.prompt_tokens)
    out, e = [], episodes.actions.shape[0]
    for i in range(0, e, chunk):  # chunk by chunk; the last one padded: one compiled shape
        sl = [jnp.asarray(x[i : i + chunk]) for x in fields]
        sl = [jnp.pad(x, [(0, chunk - x.shape[0])] + [(0, 0)] * (x.ndim - 1)) for x in sl]
        out.append(run(params, *sl)[: e - i])
    return jnp.concatenate(out, axis=0)
