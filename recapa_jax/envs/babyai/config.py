"""BabyAIConfig: the ``env`` section of an experiment on the BabyAI suite (frozen)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class BabyAIConfig:
    """Which BabyAI level and how its episodes are run.

    Attributes:
      level: a registered gymnasium id (``BabyAI-SynthSeq-v0``, any ``BabyAI-*``).
      max_steps: step cap of an episode (0 = the level's own time limit).
      prompt_len, subgoal_len, max_subgoals: padded token / subgoal sizes (72 / 17 / 4:
        the grammar's bounds, so no level's mission overflows; SynthSeq reaches 41 words).
      num_workers: worker processes for demonstrations and evaluation.
      done_ends_episode: ``done`` ends the episode (BabyAI: a no-op by default).
      ties: the oracle accepts equally short navigation alternatives.
    """

    level: str = "BabyAI-SynthSeq-v0"
    max_steps: int = 0
    prompt_len: int = 72
    subgoal_len: int = 17
    max_subgoals: int = 4
    num_workers: int = 2
    done_ends_episode: bool = False
    ties: bool = True

    def __post_init__(self):
        if not self.level.startswith("BabyAI-"):
            raise ValueError(f"env.level must be a BabyAI-* gymnasium id, got {self.level!r}")
        for name in ("prompt_len", "subgoal_len", "max_subgoals", "num_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"env.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps < 0:
            raise ValueError(f"env.max_steps must be >= 0 (0 = the level's), got {self.max_steps}")
