"""N BabyAI episodes stepped together in worker processes, with the oracle's labels.

``venv = BabyAIVecEnv(level_id, seeds, max_steps, num_workers)``; ``view =
venv.reset()``; ``view, info = venv.step(actions)``. The N environments are split
into ``num_workers`` contiguous blocks, one per spawned worker process (``_procs``);
a step sends each worker its block of actions, then gathers the answers (one pipe
round trip per worker per step; the bot's re-planning inside the workers is the
cost, see the README of this package for steps/s). ``num_workers=0`` runs the
episodes in this process.

``view`` (the state the next action is chosen in), NumPy arrays:

- ``obs`` [N, O] float32 (layout in ``obs.py``), ``t`` [N] int32 steps taken,
- ``planner_subgoal`` [N] int32: the planner's current subgoal from the completion
  markers (degraded as configured; ``episode.py``), ``true_subgoal`` [N] int32,
- ``prompt_tokens`` [N, Lp], ``subgoal_tokens`` [N, S, Ls], ``num_subgoals`` [N],
  ``family`` [N, S] (clause kinds), ``deps`` [N, S, S],
- ``done`` [N] bool (ended: success, failure, or the step limit), ``success`` [N] bool,
- ``oracle_action`` [N] int32 (the bot's action here; -1 when done or no oracle),
- ``acceptable`` [N, 7] bool (actions the oracle accepts here; all False when done):
  error injection replaces the agent's action by a uniform draw among the actions
  with ``acceptable`` False (``rollout.uniform_among``),
- ``seed`` [N] int64,
- ``state_changing`` [N, 7] bool (the pickup / drop / toggle that would change the grid
  here: the ``slip`` regime's candidates, less the acceptable ones),
- ``subgoal_done`` [N, S] bool (the verifier's completions so far, true, not the
  markers), ``flags`` [N, 5] bool (failure-taxonomy flags raised so far),
  ``failure_tag`` [N] int32 (the primary tag once the episode ended, else -1): the
  episode's record, final once ``done``.

``info`` (labels of the action just executed; ``episode.py`` defines them):
``valid`` [N] (the step happened: the episode had not ended before it),
``executed_action``, ``error_action``, ``error_subgoal``, ``action_ok``,
``oracle_action`` (the bot's action in the state the step was taken in),
``acceptable`` [N, 7] (there), ``subgoal`` (the true current subgoal of the step),
``ended`` (the episode ended at this step), ``success`` and ``failure_tag`` (set at
the step an episode ends: taxonomy ids, ``TAGS`` names, -1 success / untagged).

Finished episodes stay finished (no auto-reset): stepping them is a no-op with
``valid`` False; ``reset(seeds)`` starts new episodes (optionally new seeds). The
fields fixed for an episode (tokens, ``num_subgoals``, ``family``, ``deps``, ``seed``)
are sent once per reset and shared, read-only, by every later view; only the
changing fields cross the pipes per step.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import numpy as np

from recapa_jax.envs.babyai import _procs, levels, vocab
from recapa_jax.envs.babyai._worker import Block
from recapa_jax.envs.babyai.episode import MarkerConfig, check_int
from recapa_jax.envs.babyai.obs import NUM_ACTIONS


class BabyAIVecEnv:
    """See the module docstring.

    Args:
      level_id: a registered BabyAI level id.
      seeds: [N] level seeds of the first episodes.
      max_steps: step limit per episode (None: the level's own).
      num_workers: worker processes (0: in this process); at most N are used.
      marker_drop_prob, marker_delay_prob, marker_delay_steps, marker_seed: completion
        marker degradation (``episode.py``).
      prompt_len, subgoal_len, max_subgoals: padded sizes Lp, Ls, S.
      done_ends_episode: ``done`` ends the episode as a failure (default: a no-op).
      ties: the oracle's navigation-tie analysis (see ``oracle.py``).
    """

    def __init__(
        self,
        level_id: str,
        seeds: Sequence[int],
        max_steps: int | None = None,
        num_workers: int = 2,
        marker_drop_prob: float = 0.0,
        marker_delay_prob: float = 0.0,
        marker_delay_steps: int = 0,
        marker_seed: int = 0,
        *,
        prompt_len: int = vocab.MAX_PROMPT_LEN,
        subgoal_len: int = vocab.MAX_SUBGOAL_LEN,
        max_subgoals: int = vocab.MAX_SUBGOALS,
        done_ends_episode: bool = False,
        ties: bool = True,
    ):
        self._workers: list[_procs.Worker] = []
        self._local: Block | None = None
        self._static: dict | None = None
        self._view: dict | None = None
        self.closed = False
        self.level_id = levels.check_level(level_id)
        self.seeds = self._check_seeds(seeds, None)
        self.num_envs = int(self.seeds.size)
        self.num_actions = NUM_ACTIONS
        check_int("num_workers", num_workers, 0)
        check_int("max_steps", max_steps, 1, none_ok=True)
        markers = MarkerConfig(marker_drop_prob, marker_delay_prob, marker_delay_steps, marker_seed)
        runner = dict(
            max_steps=max_steps,
            prompt_len=prompt_len,
            subgoal_len=subgoal_len,
            max_subgoals=max_subgoals,
            markers=markers,
            ties=ties,
            done_ends_episode=done_ends_episode,
        )
        n_workers = min(int(num_workers), self.num_envs)
        self._blocks = np.array_split(np.arange(self.num_envs), max(1, n_workers))
        if n_workers == 0:
            self._local = Block(self.level_id, self.num_envs, runner)
        else:
            self._start_workers(n_workers, runner)

    # ----------------------------------------------------------------- helpers --
    def _start_workers(self, n: int, runner: dict) -> None:
        """One worker per block, each building its :class:`Block` (all closed on failure)."""
        try:
            self._workers = _procs.start_workers(n, name="babyai-vec")
            for w, block in zip(self._workers, self._blocks, strict=True):
                w.send(
                    "vec_init", {"level_id": self.level_id, "count": len(block), "runner": runner}
                )
            for w in self._workers:
                w.recv()
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _check_seeds(seeds, n: int | None) -> np.ndarray:
        arr = np.asarray(seeds)
        if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"seeds must be a non-empty 1-D sequence of ints, got {seeds!r}")
        if (arr < 0).any():
            raise ValueError("seeds must be non-negative")
        if n is not None and arr.size != n:
            raise ValueError(f"{arr.size} seeds for {n} environments")
        return arr.astype(np.int64)

    def _check_open(self):
        if self.closed:
            raise RuntimeError("BabyAIVecEnv is closed")

    def _run(self, command: str, arg: np.ndarray) -> tuple[dict, dict]:
        """``Block.reset(seeds)`` / ``Block.step(actions)`` of every block, concatenated."""
        if self._local is not None:
            return getattr(self._local, command)(arg)
        for w, block in zip(self._workers, self._blocks, strict=True):
            w.send(command, arg[block])
        answers = [w.recv() for w in self._workers]  # per worker: (first dict, second dict)
        halves = zip(*answers, strict=True)
        return tuple({k: np.concatenate([d[k] for d in ds]) for k in ds[0]} for ds in halves)

    # --------------------------------------------------------------------- API --
    def reset(self, seeds: Sequence[int] | None = None) -> dict:
        """Start new episodes (``seeds`` [N], default: the constructor's) -> view."""
        self._check_open()
        if seeds is not None:
            self.seeds = self._check_seeds(seeds, self.num_envs)
        static, dynamic = self._run("reset", self.seeds)
        for x in static.values():
            x.flags.writeable = False  # shared by every view of these episodes
        self._static = static
        self._view = {**dynamic, **static}
        return self._view

    def step(self, actions) -> tuple[dict, dict]:
        """Execute ``actions`` [N] int (in [0, 7)) -> (view, info)."""
        self._check_open()
        if self._view is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(
                f"actions must be an int array of shape ({self.num_envs},), got {a.dtype} {a.shape}"
            )
        if ((a < 0) | (a >= NUM_ACTIONS)).any():
            raise ValueError(f"actions must be in [0, {NUM_ACTIONS}), got {a.tolist()}")
        dynamic, info = self._run("step", a.astype(np.int32))
        self._view = {**dynamic, **self._static}
        return self._view, info

    @property
    def worker_pids(self) -> list[int]:
        return [w.pid for w in self._workers]

    def close(self) -> None:
        """Stop the workers (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for w in self._workers:
            w.close()
        self._workers = []
        self._local = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        with contextlib.suppress(Exception):  # interpreter shutdown
            self.close()
