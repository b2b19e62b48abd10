"""The vectorised environment: no auto-reset and ``valid``, workers agree with the
in-process path, degraded markers, error injection, loud errors, clean shutdown."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from recapa_jax.envs.babyai import BabyAIVecEnv, obs

VIEW_KEYS = {
    "obs": ((150,), np.float32),
    "t": ((), np.int32),
    "planner_subgoal": ((), np.int32),
    "true_subgoal": ((), np.int32),
    "prompt_tokens": ((72,), np.int32),
    "subgoal_tokens": ((4, 17), np.int32),
    "num_subgoals": ((), np.int32),
    "family": ((4,), np.int32),
    "deps": ((4, 4), np.bool_),
    "done": ((), np.bool_),
    "success": ((), np.bool_),
    "oracle_action": ((), np.int32),
    "acceptable": ((7,), np.bool_),
    "state_changing": ((7,), np.bool_),
    "seed": ((), np.int64),
    "subgoal_done": ((4,), np.bool_),
    "flags": ((5,), np.bool_),
    "failure_tag": ((), np.int32),
}
INFO_KEYS = {
    "valid": ((), np.bool_),
    "executed_action": ((), np.int32),
    "error_action": ((), np.bool_),
    "error_subgoal": ((), np.bool_),
    "action_ok": ((), np.bool_),
    "oracle_action": ((), np.int32),
    "acceptable": ((7,), np.bool_),
    "subgoal": ((), np.int32),
    "ended": ((), np.bool_),
    "success": ((), np.bool_),
    "failure_tag": ((), np.int32),
}


def check_fields(d, spec, n):
    assert set(d) == set(spec)
    for k, (shape, dtype) in spec.items():
        assert d[k].shape == (n, *shape), k
        assert d[k].dtype == dtype, k


def bot_actions(view):
    return np.where(view["oracle_action"] >= 0, view["oracle_action"], obs.LEFT).astype(np.int32)


def test_no_auto_reset_and_valid():
    n = 3
    with BabyAIVecEnv("BabyAI-GoToRedBallNoDists-v0", [0, 1, 2], num_workers=0) as venv:
        view = venv.reset()
        check_fields(view, VIEW_KEYS, n)
        assert (view["t"] == 0).all() and not view["done"].any()
        ended_at = np.full(n, -1)
        for k in range(40):
            before = {key: v.copy() for key, v in view.items()}
            view, info = venv.step(bot_actions(view))
            check_fields(info, INFO_KEYS, n)
            was_done = before["done"]
            # steps of finished episodes did not happen and changed nothing
            assert (info["valid"] == ~was_done).all()
            for i in np.flatnonzero(was_done):
                assert not info["ended"][i] and info["executed_action"][i] == -1
                for key in ("obs", "t", "done", "success"):
                    assert (view[key][i] == before[key][i]).all()
            ended_at[info["ended"] & (ended_at < 0)] = k
            assert (info["success"] == info["ended"] & view["success"]).all()
            if view["done"].all():
                break
        assert view["done"].all() and view["success"].all()
        assert (view["t"] == ended_at + 1).all()
        # the episode record: every clause verified, no failure tag
        ns = view["num_subgoals"]
        assert (view["subgoal_done"] == (np.arange(4)[None] < ns[:, None])).all()
        assert (view["failure_tag"] == -1).all()
        assert not info["error_action"].any()
        view2, info2 = venv.step(np.zeros(n, np.int32))
        assert not info2["valid"].any() and (view2["t"] == view["t"]).all()
        assert (view2["oracle_action"] == -1).all() and not view2["acceptable"].any()
        # reset starts new episodes, here from new seeds
        view = venv.reset([5, 6, 7])
        assert (view["t"] == 0).all() and not view["done"].any()
        assert view["seed"].tolist() == [5, 6, 7]


def test_workers_match_in_process_and_shut_down():
    seeds = [10, 11, 12, 13, 14]
    rng = np.random.default_rng(1)
    script = rng.integers(0, 7, size=(12, len(seeds)))
    runs = []
    for workers in (0, 2):
        venv = BabyAIVecEnv("BabyAI-SynthSeq-v0", seeds, max_steps=40, num_workers=workers)
        pids = venv.worker_pids
        assert len(pids) == workers
        view = venv.reset()
        steps = [view]
        for k, a in enumerate(script):
            act = np.where(k % 2 == 0, bot_actions(view), a).astype(np.int32)
            view, info = venv.step(act)
            steps += [view, info]
        venv.close()
        venv.close()  # idempotent
        for pid in pids:  # gone, and reaped: no zombie left behind
            assert not os.path.exists(f"/proc/{pid}"), f"worker {pid} not reaped after close()"
        with pytest.raises(RuntimeError, match="closed"):
            venv.step(np.zeros(len(seeds), np.int32))
        runs.append(steps)
    for a, b in zip(*runs, strict=True):
        for key in a:
            assert (a[key] == b[key]).all(), key


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def test_workers_die_with_their_parent(tmp_path):
    # The parent skips recapa_jax.envs.__init__ (the MJX suite: JAX, MuJoCo) to stay fast,
    # as the workers do (see _bootstrap.py).
    code = textwrap.dedent(
        """
        import os, signal, sys, types

        with open(os.environ["MARKER"], "a") as f:  # who runs this file's top level
            f.write(__name__ + "\\n")

        if __name__ == "__main__":
            import recapa_jax

            stub = types.ModuleType("recapa_jax.envs")
            stub.__path__ = [os.path.join(os.path.dirname(recapa_jax.__file__), "envs")]
            sys.modules["recapa_jax.envs"] = stub
            from recapa_jax.envs.babyai.vec_env import BabyAIVecEnv

            venv = BabyAIVecEnv("BabyAI-GoToObj-v0", [0, 1], num_workers=2)
            venv.reset()
            print("PIDS", " ".join(map(str, venv.worker_pids)), flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    path = tmp_path / "parent.py"
    path.write_text(code)
    marker = tmp_path / "marker"
    proc = subprocess.run(
        [sys.executable, str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=os.getcwd(),
        env={**os.environ, "MARKER": str(marker)},
    )
    assert proc.returncode == -9, proc.stderr
    line = next(x for x in proc.stdout.splitlines() if x.startswith("PIDS"))
    pids = [int(p) for p in line.split()[1:]]
    assert len(pids) == 2
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids)
    # the workers did not re-run the parent's main module (spawn would, as __mp_main__)
    assert marker.read_text().split() == ["__main__"]


def test_worker_errors_carry_the_traceback():
    from recapa_jax.envs.babyai import _procs

    w = _procs.Worker()
    try:
        with pytest.raises(_procs.WorkerError, match="unknown worker command 'nope'"):
            w.call("nope")
        with pytest.raises(_procs.WorkerError, match="Traceback"):
            w.call("step", [0])  # before vec_init
        assert w.call("vec_init", {"level_id": "BabyAI-GoToObj-v0", "count": 1, "runner": {}}) == 1
        modules = w.call("modules")
        assert "minigrid" in modules and "jax" not in modules and "mujoco" not in modules
    finally:
        w.close()
    assert not os.path.exists(f"/proc/{w.pid}")


def _subgoal_trace(venv):
    view = venv.reset()
    planner, true = [view["planner_subgoal"].copy()], [view["true_subgoal"].copy()]
    while not view["done"].all():
        view, _ = venv.step(bot_actions(view))
        planner.append(view["planner_subgoal"].copy())
        true.append(view["true_subgoal"].copy())
    return np.stack(planner), np.stack(true), view


LEVEL2 = "BabyAI-OpenTwoDoors-v0"  # "open the X door, then open the Y door"


def test_degraded_markers_drop_and_delay():
    seeds = [0, 1]
    with BabyAIVecEnv(LEVEL2, seeds, num_workers=0) as venv:
        planner, true, view = _subgoal_trace(venv)
    assert (planner == true).all() and view["success"].all()
    assert (true.max(0) == 1).all()  # the second clause was reached
    with BabyAIVecEnv(LEVEL2, seeds, num_workers=0, marker_drop_prob=1.0) as venv:
        planner, true_d, view = _subgoal_trace(venv)
    assert (planner == 0).all() and (true_d == true).all() and view["success"].all()
    d = 3
    with BabyAIVecEnv(
        LEVEL2, seeds, num_workers=0, marker_delay_prob=1.0, marker_delay_steps=d
    ) as venv:
        planner, true_l, _ = _subgoal_trace(venv)
    assert (true_l == true).all()
    assert (planner[d:] == true[:-d]).all() and (planner[:d] == 0).all()
    # partial degradation is seeded: the same marker_seed gives the same markers
    traces = []
    for _ in range(2):
        with BabyAIVecEnv(
            "BabyAI-GoToSeq-v0", [0, 4], num_workers=0, marker_drop_prob=0.5, marker_seed=7
        ) as venv:
            traces.append(_subgoal_trace(venv)[0])
    assert (traces[0] == traces[1]).all()


def test_injected_errors_are_labelled():
    rng = np.random.default_rng(0)
    with BabyAIVecEnv("BabyAI-GoToObj-v0", [0, 1, 2, 3], max_steps=20, num_workers=0) as venv:
        view = venv.reset()
        for _ in range(6):
            acc = view["acceptable"]  # a wrong action wherever the oracle judges one
            injected = (~acc).any(-1) & acc.any(-1)
            actions = bot_actions(view)
            for i in np.flatnonzero(injected):
                actions[i] = rng.choice(np.flatnonzero(~acc[i]))
            view, info = venv.step(actions)
            assert (info["error_action"] == (injected & info["valid"])).all()
            assert (injected == info["valid"]).all()
            assert not acc[np.arange(4), actions][injected].any()


def test_loud_errors():
    with pytest.raises(ValueError, match="unknown BabyAI level id"):
        BabyAIVecEnv("BabyAI-GoTo-v9", [0])
    with pytest.raises(ValueError, match="non-empty 1-D sequence of ints"):
        BabyAIVecEnv("BabyAI-GoToObj-v0", [])
    with pytest.raises(ValueError, match=r"marker_drop_prob \+ marker_delay_prob"):
        BabyAIVecEnv("BabyAI-GoToObj-v0", [0], marker_drop_prob=0.7, marker_delay_prob=0.7)
    with pytest.raises(ValueError, match="marker_delay_steps"):
        BabyAIVecEnv("BabyAI-GoToObj-v0", [0], marker_delay_prob=0.5)
    with pytest.raises(ValueError, match="max_steps must be a positive int"):
        BabyAIVecEnv("BabyAI-GoToObj-v0", [0], max_steps=0)
    venv = BabyAIVecEnv("BabyAI-GoToObj-v0", [0, 1], num_workers=0)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros(2, np.int32))
    venv.reset()
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        venv.step(np.zeros(3, np.int32))
    with pytest.raises(ValueError, match=r"in \[0, 7\)"):
        venv.step(np.array([0, 7]))
    with pytest.raises(ValueError, match="3 seeds for 2 environments"):
        venv.reset([1, 2, 3])
    venv.close()


def test_state_changing_actions_by_hand():
    """The slip regime's candidates: what a pickup, drop or toggle would change, on
    hand-placed cells in front of the agent."""
    from minigrid.core.world_object import Ball, Box, Door, Key

    from recapa_jax.envs.babyai import levels
    from recapa_jax.envs.babyai.episode import state_changing

    env = levels.make_env("BabyAI-GoToRedBallNoDists-v0")
    env.reset(seed=0)
    front = tuple(env.front_pos)

    def changing(cell, carrying=None):
        env.grid.set(*front, cell)
        env.carrying = carrying
        out = state_changing(env)
        assert not out[[obs.LEFT, obs.RIGHT, obs.FORWARD, obs.DONE]].any()
        return {a for a in (obs.PICKUP, obs.DROP, obs.TOGGLE) if out[a]}

    assert changing(None) == set()  # nothing in front, nothing carried
    assert changing(None, Key("red")) == {obs.DROP}
    assert changing(Ball("red")) == {obs.PICKUP}
    assert changing(Ball("red"), Key("red")) == set()  # hands full, cell full
    assert changing(Box("red")) == {obs.PICKUP, obs.TOGGLE}  # a box may be carried or opened
    assert changing(Door("red")) == {obs.TOGGLE}
    assert changing(Door("red", is_locked=True)) == set()
    assert changing(Door("red", is_locked=True), Key("blue")) == set()
    assert changing(Door("red", is_locked=True), Key("red")) == {obs.TOGGLE}
