"""The oracle's labels: zero on bot episodes, one on injected errors; navigation
ties; subgoal-level labels and the failure taxonomy on scripted agents."""

from __future__ import annotations

import numpy as np
import pytest
from minigrid.core.constants import DIR_TO_VEC
from minigrid.envs.babyai.core.verifier import (
    BeforeInstr,
    GoToInstr,
    ObjDesc,
    PickupInstr,
    PutNextInstr,
)
from minigrid.utils.baby_ai_bot import BabyAIBot

from recapa_jax.envs.babyai import levels, obs
from recapa_jax.envs.babyai.episode import (
    ENTITY_GROUNDING,
    LOOPING,
    PREMATURE_TERMINATION,
    SUBGOAL_ORDERING,
    TIMEOUT,
    EpisodeRunner,
)
from recapa_jax.envs.babyai.oracle import BotOracle, make_bot, navigation_ties
from recapa_jax.envs.babyai.planner import plan_instrs

BOT_LEVELS = {
    "BabyAI-GoToSeq-v0": [2],
    "BabyAI-SynthSeq-v0": [1, 2],
    "BabyAI-BossLevel-v0": [7],
    "BabyAI-KeyCorridorS3R2-v0": [0],
    "BabyAI-UnblockPickup-v0": [1],
    "BabyAI-PutNextS5N2-v0": [0],
}


@pytest.mark.parametrize("level_id", sorted(BOT_LEVELS))
def test_labels_are_zero_on_bot_episodes(level_id, run_bot):
    runner = EpisodeRunner(level_id)  # ties on, as for an agent
    for seed in BOT_LEVELS[level_id]:
        infos, views = run_bot(runner, seed, record=True)
        assert runner.success
        for v, info in zip(views, infos, strict=True):
            assert v["acceptable"][v["oracle_action"]]
            assert info["valid"] and info["oracle_action"] == v["oracle_action"]
            assert not info["error_action"] and not info["error_subgoal"]
        assert infos[-1]["failure_tag"] == -1 and infos[-1]["ended"]


def test_bot_speedup_is_faithful():
    """The deque search bound by make_bot takes the bot's exact decisions."""

    def actions(level_id, seed, fast):
        env = levels.make_env(level_id)
        levels.quiet_reset(env, seed)
        bot, out = make_bot(env, fast), []
        for _ in range(env.max_steps):
            a = bot.replan()
            out.append(int(a))
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        return out, bot.bfs_counter, bot.bfs_step_counter

    for level_id, seed in [("BabyAI-UnblockPickup-v0", 1), ("BabyAI-BossLevel-v0", 7)]:
        assert actions(level_id, seed, True) == actions(level_id, seed, False)


def test_injected_wrong_turn_is_labelled_and_recovered(run_bot):
    runner = EpisodeRunner("BabyAI-GoToSeq-v0")
    clean = run_bot(runner, 2)
    runner.reset(2)
    labels = []
    for t in range(3 * len(clean)):
        v = runner.view()
        a = int(v["oracle_action"])
        if t == 5:
            wrong = [x for x in (obs.LEFT, obs.RIGHT) if not v["acceptable"][x]]
            assert wrong, "the test needs a step where a turn is wrong"
            a = wrong[0]
        labels.append(runner.step(a))
        if runner.ended:
            break
    assert runner.success
    errors = [bool(i["error_action"]) for i in labels]
    assert errors[5] and sum(errors) == 1
    assert not any(i["error_subgoal"] for i in labels)
    assert len(labels) > len(clean)  # the detour costs steps


def test_navigation_tie_target_straight_behind():
    """Target two cells straight behind: left and right are both shortest, forward not."""
    env = levels.make_env("BabyAI-GoToObj-v0")
    for seed in range(20):
        levels.quiet_reset(env, seed)
        target = next(c for c in env.grid.grid if c is not None and c.type != "wall")
        p = np.array(target.cur_pos)
        found = False
        for d in range(4):
            v = np.array(DIR_TO_VEC[d])
            cells = [p + v, p + 2 * v, p + 3 * v]
            if all(env.grid.get(*c) is None for c in cells):
                env.agent_pos, env.agent_dir = p + 2 * v, d
                found = True
                break
        if found:
            break
    assert found
    bot = make_bot(env)
    bot.vis_mask[:] = True  # the map is known: the target need not be explored for
    action = bot.replan()
    assert action in (obs.LEFT, obs.RIGHT)
    assert navigation_ties(bot, env) == {obs.LEFT, obs.RIGHT}
    oracle = BotOracle.__new__(BotOracle)
    oracle.__dict__.update(
        env=env, plan=None, ties=True, fast=True, available=True, bot=bot, action=int(action)
    )
    oracle._acceptable = None
    acc = oracle.acceptable()
    assert acc[obs.LEFT] and acc[obs.RIGHT] and acc.sum() == 2


def _objects(env, types=("ball", "box", "key")):
    """Objects of the level that a description (type, colour) picks out uniquely, with
    their descriptions, farthest from the agent first."""
    out = []
    for o in env.grid.grid:
        if o is not None and o.type in types:
            d = ObjDesc(o.type, o.color)
            if len(d.find_matching_objs(env)[0]) == 1:
                out.append((o, ObjDesc(o.type, o.color)))
    dist = [
        abs(o.cur_pos[0] - env.agent_pos[0]) + abs(o.cur_pos[1] - env.agent_pos[1]) for o, _ in out
    ]
    return [out[i] for i in np.argsort(dist, kind="stable")[::-1]]


def _helper_bot(env, instr):
    """A bot that solves ``instr`` (not the episode's mission), sharing the env."""
    saved = env.instrs
    instr.reset_verifier(env)
    env.instrs = instr
    bot = BabyAIBot(env)
    env.instrs = saved
    return bot


LEVEL, SEED = "BabyAI-GoToLocalS8N7-v0", 3


def test_out_of_order_work_is_a_subgoal_error():
    """Mission "go to A, then pick up B"; the agent picks up B first."""
    runner = EpisodeRunner(LEVEL, max_steps=60)
    chosen = {}

    def mission(env):
        objs = _objects(env)
        (a, da), (b, db) = objs[0], objs[-1]  # A far away, B close: no detour past A
        chosen.update(a=a, b=b)
        return BeforeInstr(GoToInstr(da), PickupInstr(db))

    runner.reset(SEED, mission=mission)
    helper = _helper_bot(runner.env, PickupInstr(ObjDesc(chosen["b"].type, chosen["b"].color)))
    labels = []
    while runner.env.carrying is None and not runner.ended:
        labels.append(runner.step(int(helper.replan())))
    assert runner.env.carrying is chosen["b"]
    last = labels[-1]
    assert last["executed_action"] == obs.PICKUP
    assert last["error_action"] and last["error_subgoal"]
    assert not any(i["error_subgoal"] for i in labels[:-1])
    assert runner.flag_step[SUBGOAL_ORDERING] == len(labels) - 1
    while not runner.ended:  # give up: no-ops until the limit
        runner.step(obs.DONE)
    assert not runner.success
    assert runner.failure_tag == SUBGOAL_ORDERING


def test_wrong_object_is_entity_grounding_then_noops_loop():
    runner = EpisodeRunner(LEVEL, max_steps=80)
    chosen = {}

    def mission(env):
        objs = _objects(env)
        (_, da), (c, _) = objs[0], objs[-1]
        chosen.update(c=c)
        return GoToInstr(da)

    runner.reset(SEED, mission=mission)
    c = chosen["c"]
    helper = _helper_bot(runner.env, PickupInstr(ObjDesc(c.type, c.color)))
    while runner.env.carrying is None and not runner.ended:
        info = runner.step(int(helper.replan()))
    assert info["executed_action"] == obs.PICKUP and info["error_action"]
    assert runner.flag_step[ENTITY_GROUNDING] == runner.t - 1
    t_pick = runner.t
    for _ in range(3):
        runner.step(obs.DONE)
    assert runner.flag_step[LOOPING] == t_pick + 2  # the third no-op in a row
    while not runner.ended:
        runner.step(obs.DONE)
    assert runner.failure_tag == ENTITY_GROUNDING


def _pickup_mission(env):
    """A mission that turning and walking never complete (it needs a pickup)."""
    return PickupInstr(_objects(env)[0][1])


def test_a_third_visit_without_progress_is_looping():
    """Spinning in place: back at the start after 4 turns (the bot looks around so too),
    a loop at the 8th (the third visit); the limit adds timeout, the loop stays the tag."""
    runner = EpisodeRunner(LEVEL, max_steps=12)
    runner.reset(SEED, mission=_pickup_mission)
    for _ in range(4):
        runner.step(obs.LEFT)
    assert (runner.flag_step < 0).all()
    for _ in range(4):
        runner.step(obs.LEFT)
    assert runner.flag_step[LOOPING] == 7
    while not runner.ended:
        runner.step(obs.LEFT)
    assert runner.flag_step[TIMEOUT] == 11 and runner.failure_tag == LOOPING


def test_running_out_of_steps_while_exploring_is_timeout():
    """Wall-following (forward when the cell ahead is free, else left) visits new
    configurations until the limit: timeout, no other flag."""
    runner = EpisodeRunner(LEVEL, max_steps=20)
    runner.reset(SEED, mission=_pickup_mission)
    while not runner.ended:
        env = runner.env
        runner.step(obs.FORWARD if env.grid.get(*env.front_pos) is None else obs.LEFT)
    assert not runner.success and runner.t == 20
    assert runner.flag_step[TIMEOUT] == 19 and (runner.flag_step[:TIMEOUT] < 0).all()
    assert runner.failure_tag == TIMEOUT
    assert runner.view()["flags"].tolist() == [False] * TIMEOUT + [True]


def test_dropping_the_putnext_object_abandons_the_subgoal():
    runner = EpisodeRunner(LEVEL, max_steps=100)
    chosen = {}

    def mission(env):
        (a, da), (b, db) = _objects(env, ("ball", "key"))[:2]
        chosen.update(a=a)
        return PutNextInstr(da, db)

    runner.reset(SEED, mission=mission)
    while runner.env.carrying is None:
        assert not runner.step(int(runner.view()["oracle_action"]))["error_action"]
    assert runner.env.carrying is chosen["a"]
    for _ in range(20):
        v = runner.view()
        if v["oracle_action"] == obs.FORWARD and runner.env.grid.get(*runner.env.front_pos) is None:
            break
        runner.step(int(v["oracle_action"]))
    info = runner.step(obs.DROP)
    assert info["action_ok"] and info["error_action"] and info["error_subgoal"]
    # the oracle re-plans from there (picks it up again) and finishes the mission
    labels = []
    while not runner.ended:
        labels.append(runner.step(int(runner.view()["oracle_action"])))
    assert runner.success and not any(i["error_action"] for i in labels)


def test_done_ends_the_episode_only_when_asked():
    runner = EpisodeRunner("BabyAI-GoToObj-v0", max_steps=10)
    runner.reset(0)
    info = runner.step(obs.DONE)
    assert info["error_action"] and not info["action_ok"] and not info["ended"]
    runner = EpisodeRunner("BabyAI-GoToObj-v0", done_ends_episode=True)
    runner.reset(0)
    info = runner.step(obs.DONE)
    assert info["ended"] and not info["success"] and info["error_subgoal"]
    assert info["failure_tag"] == PREMATURE_TERMINATION


def test_oracle_recovers_after_the_agent_opens_a_box():
    """Opening a box makes the bot raise; the oracle rebuilds it on the same state."""
    for seed in range(40):
        runner = EpisodeRunner("BabyAI-GoToLocalS8N7-v0", max_steps=150)
        runner.reset(seed)
        boxes = [(o, d) for o, d in _objects(runner.env, ("box",))]
        target = runner.plan.subgoals[0].instr.desc.obj_set
        boxes = [(o, d) for o, d in boxes if not any(o is t for t in target)]
        if boxes:
            break
    box, desc = boxes[0]
    helper = _helper_bot(runner.env, GoToInstr(desc))
    while runner.env.grid.get(*runner.env.front_pos) is not box:
        runner.step(int(helper.replan()))
        assert not runner.ended
    info = runner.step(obs.TOGGLE)
    assert info["error_action"] and info["action_ok"]
    assert runner.flag_step[ENTITY_GROUNDING] == runner.t - 1
    assert runner.oracle.available and runner.oracle.rebuilds == 1
    while not runner.ended:
        assert not runner.step(int(runner.view()["oracle_action"]))["error_action"]
    assert runner.success


def test_oracle_unavailable_accepts_everything():
    env = levels.make_env("BabyAI-GoToObj-v0")
    levels.quiet_reset(env, 0)
    oracle = BotOracle(env, plan_instrs(env.instrs))
    oracle.available, oracle.action, oracle._acceptable = False, -1, None
    assert oracle.acceptable().all()


# The levels minigrid's BabyAIBot docstring lists as beyond it.
KNOWN_BOT_FAILURES = {
    "BabyAI-KeyInBox-v0",
    "BabyAI-PutNextS5N2Carrying-v1",
    "BabyAI-PutNextS6N3Carrying-v1",
    "BabyAI-PutNextS7N4Carrying-v1",
}


def test_every_registered_level_runs_with_zero_labels():
    """No level-specific code: one bot episode of each of the ~96 registered levels is
    planned, tokenised, labelled (all zero) and solved, except where the bot itself is
    known to fail (then the oracle reports itself unavailable)."""
    failed = set()
    for i, level_id in enumerate(levels.list_levels()):
        runner = EpisodeRunner(level_id, ties=i % 3 == 0)  # the tie search on a third
        runner.reset(0)
        while not runner.ended and runner.oracle.available:
            info = runner.step(int(runner.view()["oracle_action"]))
            assert not info["error_action"] and not info["error_subgoal"], level_id
        if not runner.success:
            failed.add(level_id)
            assert not runner.oracle.available, level_id
        else:
            assert runner.done.all(), level_id
    assert failed == KNOWN_BOT_FAILURES
