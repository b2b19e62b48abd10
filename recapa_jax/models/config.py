"""ModelConfig: every architectural choice of ReCAPA, including the ablation switches.

All fields are static (they change the compiled program). Data-dependent sizes
(``obs_dim``, ``num_actions``, ``vocab_size``) default to the synthetic data set;
the main job replaces them from its environment with ``dataclasses.replace``.

Ablations (paper Sections 4.1, Appendix B/C) are configuration, not forks:

- ``use_subgoal_level=False``   "w/o Subgoal-Level" / HPCC-AT: the action level predicts the
  trajectory level directly.
- ``use_trajectory_level=False`` "w/o Trajectory-Level" / HPCC-AS.
- ``use_action_level=False``    HPCC-ST: the action encoder still feeds the action head, but
  takes no part in the hierarchy (no z^a -> z^s prediction, no action-level score field).
- ``flat_head=True``            FlatHead: one causal decoder over the whole prefix
  (``trajectory_window`` steps), no levels above it.
- ``stop_gradient_between_levels=True`` coupling "separate": predictors read
  ``stop_gradient(z^l)``, so no gradient crosses levels.
- loss switches (``use_prediction``, ``use_score``, ``alignment``) live in ``LossConfig``;
  frozen parameter groups live in ``TrainConfig``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

LEVELS = ("action", "subgoal", "trajectory")

# Top-level module names of the composed model (params["params"][name]).
MODULE_NAMES = (
    "text_encoder",
    "prompt_token_encoder",
    "action_encoder",
    "action_head",
    "action_predictor",
    "score_action",
    "subgoal_encoder",
    "subgoal_predictor",
    "score_subgoal",
    "trajectory_encoder",
    "step_features",
    "memory",
    "goal_readout",
    "forward_head",
)

# Parameter groups by level, for "Frozen Traj-Level" and the Separate-* stage orders.
PARAM_GROUPS = {
    "text": ("text_encoder", "prompt_token_encoder"),
    "action": (
        "action_encoder",
        "action_head",
        "action_predictor",
        "score_action",
        "step_features",
        "memory",
        "goal_readout",
    ),
    "subgoal": ("subgoal_encoder", "subgoal_predictor", "score_subgoal"),
    "trajectory": ("trajectory_encoder",),
}

# Modules the two stages never train (stage_frozen adds them to every stage's frozen
# set): the forward head is fitted afterwards, on executed counterfactuals
ALWAYS_FROZEN = ("prompt_token_encoder", "forward_head")

# the allowed values of ModelConfig's string fields, in the order they are checked
CHOICES = {
    # attention inside the subgoal / trajectory windows: "bidirectional" (every step sees
    # the whole window) or "causal" (a step sees the steps before it: the window's copies
    # with another last action, negatives and candidates, then reuse its earlier steps' work)
    "window_attention": ("bidirectional", "causal"),
    "window_pool": ("mean", "last"),
    # the prompt tokens nu of the trajectory tier: "trainable" (the text encoder's token
    # head, trained by every loss, the alignment included, which collapses nu onto mu),
    # "stop_gradient" (that head, but the alignment and ranking terms do not train it),
    # "frozen" (a separate, never-trained text encoder: the paper's frozen Nomic encoder)
    "prompt_tokens": ("trainable", "stop_gradient", "frozen"),
    # the subgoal tier's window at step t: "current" (ending at t, o_t seen, a_t unknown:
    # what the subgoal alignment loss trains) or "previous" (ending at t-1, while training
    # aligns windows ending at t with a_t: a mismatch kept as a variant)
    "subgoal_window_mode": ("current", "previous"),
    "obs_encoder": ("mlp", "babyai_grid"),
    # what the goal look-up's keys are: "content" (each row's features plus its identity)
    # or "identity" (the identity alone: the row is found by what it is, not by what it
    # holds; the household's rows are object types), the values being the rows either way
    "goal_readout_keys": ("content", "identity"),
    # BabyAI grid encoder: "conv" (one convolution, the mission unseen) or "film" (residual
    # FiLM blocks on the pooled mission embedding, pooled at the end: BabyAI 1.1)
    "grid_encoder": ("conv", "film"),
    # a step's observation features: every level its own encoder ("per_level") or one
    # encoder all levels read ("shared": computed once per step for the whole model)
    "step_features": ("per_level", "shared"),
    # the policy's memory: "none" (the head reads the action-level window), "lstm" (an
    # LSTM over the episode's step features feeds the head; training then clones
    # behaviour on every step of sampled episodes, see data/sequences) or "attention"
    # (one causal attention block over the last memory_span steps, models/memory.py)
    "memory": ("none", "lstm", "attention"),
    "text_encoder": ("transformer", "bag"),
    "dtype": ("float32", "bfloat16"),
}


def _invalid(message: str):
    raise ValueError(f"ModelConfig.{message}")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of ReCAPA. Shapes below: B batch, d = ``d_model``.

    Windows are right-aligned step sequences (the last entry is the anchor step t):
    the action level sees ``action_window`` steps (``trajectory_window`` under
    ``flat_head``), the subgoal level ``subgoal_window // subgoal_stride`` steps spaced
    ``subgoal_stride`` apart spanning the last ``subgoal_window`` steps, the trajectory
    level the last ``trajectory_window`` steps of the prefix (the whole prefix when the
    episode is shorter).
    """

    # data-dependent sizes
    obs_dim: int = 16
    num_actions: int = 8
    vocab_size: int = 32
    max_text_len: int = 16
    # widths
    d_model: int = 64
    num_heads: int = 4
    mlp_ratio: int = 2
    head_hidden: int = 128
    score_hidden: int = 128
    score_layers: int = 2
    dropout_rate: float = 0.0
    # depth per module
    text_layers: int = 1
    action_layers: int = 1
    subgoal_layers: int = 1
    trajectory_layers: int = 1
    predictor_layers: int = 1
    # windows (in environment steps)
    action_window: int = 4
    subgoal_window: int = 12
    subgoal_stride: int = 1
    trajectory_window: int = 32
    # how the subgoal / trajectory windows pool their steps into z^l: "mean" over the
    # valid steps, or "last" (the anchor step's hidden state, which attends to all)
    window_pool: str = "mean"
    window_attention: str = "bidirectional"
    # pluggable text encoder: "transformer" (token embedding + Transformer) or "bag"
    text_encoder: str = "transformer"
    # observation encoder: "mlp" (MJX state vector) or "babyai_grid" (BabyAI's 7x7 grid)
    obs_encoder: str = "mlp"
    grid_encoder: str = "conv"
    # the MLP observation encoder FiLM-conditioned on the pooled prompt embedding
    obs_film: bool = False
    # the current subgoal's look-up in the scene (models/goal_readout.py), added to the
    # policy feature; entity_view = (rows, width) of the entity rows that end the
    # observation (derived by the suite: the household env's object_view), () = none
    goal_readout: bool = False
    goal_readout_keys: str = "content"
    entity_view: tuple[int, ...] = ()
    grid_channels: int = 32
    step_features: str = "per_level"
    memory: str = "none"
    memory_span: int = 64  # steps the "attention" memory sees (the current one included)
    # the prompt tokens nu (see CHOICES) and the subgoal tier's window
    prompt_tokens: str = "stop_gradient"
    subgoal_window_mode: str = "current"
    # the action head reads the task: the pooled prompt and current-subgoal text
    # embeddings are concatenated to the policy feature (the paper's generator takes
    # the prompt embedding as input; without it the head cannot know which object
    # the task names)
    condition_on_task: bool = True
    # ablation switches
    use_action_level: bool = True
    use_subgoal_level: bool = True
    use_trajectory_level: bool = True
    flat_head: bool = False
    stop_gradient_between_levels: bool = False
    # beyond the paper: a forward head predicting, per candidate action, whether the
    # current subgoal completes within 1..forward_horizon steps of taking it (then the
    # expert); fitted after training on executed counterfactuals (train/forward.py)
    forward_head: bool = False
    forward_horizon: int = 6
    # compute dtype of activations (params stay float32)
    dtype: str = "float32"

    def __post_init__(self):
        for name in (f.name for f in dataclasses.fields(self) if f.type == "int"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                _invalid(f"{name} must be a positive int, got {value!r}")
        if self.d_model % self.num_heads:
            _invalid(f"d_model={self.d_model} must be divisible by num_heads={self.num_heads}")
        if self.subgoal_window % self.subgoal_stride:
            _invalid(
                f"subgoal_window={self.subgoal_window} must be a multiple of "
                f"subgoal_stride={self.subgoal_stride}"
            )
        if self.use_subgoal_level and self.subgoal_window <= self.action_window:
            _invalid(
                f"subgoal_window={self.subgoal_window} must exceed "
                f"action_window={self.action_window} (W_s > W_a)"
            )
        if self.trajectory_window < self.action_window:
            _invalid(
                f"trajectory_window={self.trajectory_window} must be >= "
                f"action_window={self.action_window}"
            )
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                _invalid(f"{name}={getattr(self, name)!r}; expected one of {allowed}")
        if not 0.0 <= self.dropout_rate < 1.0:
            _invalid(f"dropout_rate={self.dropout_rate} not in [0, 1)")
        if self.goal_readout and not self.condition_on_task:
            _invalid("goal_readout needs condition_on_task=True")
        if self.flat_head and (self.use_subgoal_level or self.use_trajectory_level):
            _invalid(
                "flat_head=True collapses the hierarchy into one decoder: it needs "
                "use_subgoal_level=False and use_trajectory_level=False (the ablation variant "
                "'flat_head' sets all three: recapa_jax.variants.get('flat_head').apply(cfg))"
            )

    # ---- derived sizes -------------------------------------------------------------
    @property
    def unknown_action(self) -> int:
        """Action id meaning "no action" (before the episode start / not chosen yet)."""
        return self.num_actions

    @property
    def action_window_len(self) -> int:
        """Steps in the action-level window (the whole capped prefix under ``flat_head``)."""
        return self.trajectory_window if self.flat_head else self.action_window

    @property
    def subgoal_window_len(self) -> int:
        """Tokens (steps) in the subgoal-level window."""
        return self.subgoal_window // self.subgoal_stride

    @property
    def window_lens(self) -> dict[str, int]:
        """Steps (tokens) in the window of each encoder level."""
        lens = (self.action_window_len, self.subgoal_window_len, self.trajectory_window)
        return {lv: n for lv, n in zip(LEVELS, lens, strict=True) if lv in self.encoder_levels}

    @property
    def hpcc_levels(self) -> tuple[str, ...]:
        """Enabled levels of the hierarchy, bottom-up."""
        on = (self.use_action_level, self.use_subgoal_level, self.use_trajectory_level)
        return tuple(level for level, o in zip(LEVELS, on, strict=True) if o)

    @property
    def encoder_levels(self) -> tuple[str, ...]:
        """Levels with an encoder (the action encoder always exists: it feeds the head)."""
        return tuple(lv for lv in LEVELS if lv == "action" or lv in self.hpcc_levels)

    @property
    def prediction_pairs(self) -> tuple[tuple[str, str], ...]:
        """(l, l+1) pairs of consecutive enabled levels: level l predicts level l+1."""
        lv = self.hpcc_levels
        return tuple(zip(lv[:-1], lv[1:], strict=True))

    @property
    def score_levels(self) -> tuple[str, ...]:
        """Levels with a score field (paper: action and subgoal)."""
        return tuple(lv for lv in ("action", "subgoal") if lv in self.hpcc_levels)

    def module_names(self) -> tuple[str, ...]:
        """Top-level modules this configuration creates."""
        optional = {
            "step_features": self.step_features == "shared",
            "memory": self.memory != "none",
            "goal_readout": self.goal_readout,
            "forward_head": self.forward_head,
            "prompt_token_encoder": self.prompt_tokens == "frozen"
            and "trajectory" in self.hpcc_levels,
        }
        names = {"action_head", *(n for n, on in optional.items() if on)}
        names.update(f"{lv}_encoder" for lv in ("text", *self.encoder_levels))
        names.update(f"{src}_predictor" for src, _ in self.prediction_pairs)
        names.update(f"score_{lv}" for lv in self.score_levels)
        return tuple(n for n in MODULE_NAMES if n in names)

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)


def paper_model_config(**overrides) -> ModelConfig:
    """Bigger model for the paper preset (GPU)."""
    base = dict(
        d_model=256,
        num_heads=8,
        mlp_ratio=4,
        head_hidden=512,
        score_hidden=512,
        score_layers=3,
        text_layers=2,
        action_layers=2,
        subgoal_layers=2,
        trajectory_layers=2,
        predictor_layers=2,
        action_window=8,
        subgoal_window=32,
        subgoal_stride=2,
        trajectory_window=128,
        max_text_len=64,
    )
    base.update(overrides)
    return ModelConfig(**base)
