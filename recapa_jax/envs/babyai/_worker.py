"""The loop a BabyAI worker process runs (see ``_procs.py``; imported light, without JAX).

Commands (``(name, payload)`` -> result):

- ``"demos"``: payload ``dict(level_id, seeds, runner=kwargs)`` -> list of demonstration
  records (:func:`recapa_jax.envs.babyai.demos.run_demo`).
- ``"branch"``: payload ``dict(level_id, runner=kwargs, horizon, episodes)`` -> per
  episode :func:`recapa_jax.envs.babyai.counterfactuals.branch_episode`'s arrays.
- ``"vec_init"``: payload ``dict(level_id, count, runner=kwargs)``: a :class:`Block`.
- ``"reset"``: payload seeds [n] -> (static view fields, dynamic view fields).
- ``"step"``: payload actions [n] -> (dynamic view fields, step labels).
- ``"modules"``: -> sorted top-level names of the imported modules (workers stay light).
- ``"close"``: leave the loop.
"""

from __future__ import annotations

import sys
import traceback
import types

import numpy as np

from recapa_jax.envs.babyai import oracle
from recapa_jax.envs.babyai.counterfactuals import branch_episode
from recapa_jax.envs.babyai.demos import run_demo
from recapa_jax.envs.babyai.episode import EpisodeRunner


def stack(dicts: list[dict]) -> dict:
    """List of per-episode dicts of arrays -> dict of [n, ...] arrays."""
    return {k: np.stack([d[k] for d in dicts]) for k in dicts[0]}


class Block:
    """A block of episodes stepped together (in a worker, or in the parent process).

    ``reset(seeds) -> (static, dynamic)`` and ``step(actions) -> (dynamic, info)``,
    dicts of [n, ...] arrays (``EpisodeRunner.static_view`` / ``dynamic_view`` / step
    labels). Rows of episodes that had ended are not recomputed: their view cannot
    change and their labels are ``EpisodeRunner.empty_info``.
    """

    def __init__(self, level_id: str, count: int, runner_kwargs: dict):
        self.runners = [EpisodeRunner(level_id, **runner_kwargs) for _ in range(count)]
        self._dynamic: dict | None = None
        self._empty = EpisodeRunner.empty_info()

    def reset(self, seeds) -> tuple[dict, dict]:
        seeds = list(seeds)
        if len(seeds) != len(self.runners):
            raise ValueError(f"reset got {len(seeds)} seeds for {len(self.runners)} environments")
        for r, s in zip(self.runners, seeds, strict=True):
            r.reset(int(s))
        self._dynamic = stack([r.dynamic_view() for r in self.runners])
        return stack([r.static_view() for r in self.runners]), {
            k: v.copy() for k, v in self._dynamic.items()
        }

    def step(self, actions) -> tuple[dict, dict]:
        if self._dynamic is None:
            raise RuntimeError("reset before step")
        actions = np.asarray(actions)
        n = len(self.runners)
        info = {k: np.repeat(np.asarray(v)[None], n, axis=0) for k, v in self._empty.items()}
        dyn = self._dynamic
        for i, (r, a) in enumerate(zip(self.runners, actions, strict=True)):
            if r.ended:
                continue
            for k, v in r.step(int(a)).items():
                info[k][i] = v
            for k, v in r.dynamic_view().items():
                dyn[k][i] = v
        return {k: v.copy() for k, v in dyn.items()}, info


def _runner(state: types.SimpleNamespace, payload) -> EpisodeRunner:
    """The worker's episode runner for ``payload``'s level and arguments (kept between
    commands: building one loads the level)."""
    key = (payload["level_id"], tuple(sorted(payload["runner"].items())))
    if state.runner_key != key:
        state.runner = EpisodeRunner(payload["level_id"], **payload["runner"])
        state.runner_key = key
    return state.runner


def _handle(state: types.SimpleNamespace, command: str, payload):
    if command == "demos":
        return [run_demo(_runner(state, payload), s) for s in payload["seeds"]]
    if command == "branch":
        r, h = _runner(state, payload), payload["horizon"]
        return [branch_episode(r, *ep, h) for ep in payload["episodes"]]
    if command == "vec_init":
        state.block = Block(payload["level_id"], payload["count"], payload["runner"])
        return len(state.block.runners)
    if command == "modules":
        return sorted({name.split(".")[0] for name in sys.modules})
    if command in ("reset", "step"):
        if state.block is None:
            raise RuntimeError(f"{command} before vec_init")
        return getattr(state.block, command)(payload)
    raise ValueError(f"unknown worker command {command!r}")


def serve(conn) -> None:
    oracle.DEADLINE_ENABLED = True  # this process is ours: SIGALRM may bound a re-plan
    state = types.SimpleNamespace(block=None, runner=None, runner_key=None)
    while True:
        try:
            command, payload = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return  # the parent is gone
        if command == "close":
            return
        try:
            result = ("ok", _handle(state, command, payload))
        except Exception:  # noqa: BLE001 - reported to the parent, which raises it
            result = ("error", traceback.format_exc())
        try:
            conn.send(result)
        except (EOFError, OSError):
            return
