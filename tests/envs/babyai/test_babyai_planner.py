"""The planner: instruction trees of every type and nesting -> ordered subgoals with
dependencies; completion predicates against the verifier's own success signal."""

from __future__ import annotations

import numpy as np
import pytest
from minigrid.envs.babyai.core.verifier import (
    AfterInstr,
    AndInstr,
    BeforeInstr,
    GoToInstr,
    ObjDesc,
    OpenInstr,
    PickupInstr,
    PutNextInstr,
)
from minigrid.utils.baby_ai_bot import BabyAIBot

from recapa_jax.envs.babyai import levels, planner, vocab
from recapa_jax.envs.babyai.episode import EpisodeRunner
from recapa_jax.envs.babyai.planner import GOTO, OPEN, PICKUP, PUTNEXT, plan_instrs


def valid_order(plan, order) -> bool:
    """Whether the sequence of subgoal indices ``order`` respects ``plan.deps``."""
    seen: set[int] = set()
    for j in order:
        if not all(int(i) in seen for i in np.flatnonzero(plan.deps[int(j)])):
            return False
        seen.add(int(j))
    return True


def goto(color="red", typ="ball", loc=None):
    return GoToInstr(ObjDesc(typ, color, loc))


def pickup(color="blue", typ="key"):
    return PickupInstr(ObjDesc(typ, color))


def open_(color="green"):
    return OpenInstr(ObjDesc("door", color))


def putnext(a="yellow", b="purple"):
    return PutNextInstr(ObjDesc("box", a), ObjDesc("ball", b))


def test_single_clause_of_each_kind():
    for instr, kind, text in [
        (goto(), GOTO, "go to the red ball"),
        (pickup(), PICKUP, "pick up the blue key"),
        (open_(), OPEN, "open the green door"),
        (putnext(), PUTNEXT, "put the yellow box next to the purple ball"),
        (goto(None, None, "front"), GOTO, "go to the object in front of you"),
        (goto("grey", "door", "left"), GOTO, "go to the grey door on your left"),
    ]:
        plan = plan_instrs(instr)
        assert plan.num_subgoals == 1
        assert plan.kinds.tolist() == [kind]
        assert plan.texts == [text]
        assert not plan.deps.any()
        assert plan.subgoals[0].parent is None
        assert planner.mission_text(instr) == text


def test_before_after_and():
    a, b = goto(), pickup()
    p = plan_instrs(BeforeInstr(a, b))
    assert [s.instr for s in p.subgoals] == [a, b]
    assert p.deps.tolist() == [[False, False], [True, False]]
    assert [s.slot for s in p.subgoals] == ["a_done", "b_done"]
    # After(a, b): "a after you b" -> b first
    a, b = goto(), pickup()
    p = plan_instrs(AfterInstr(a, b))
    assert [s.instr for s in p.subgoals] == [b, a]
    assert p.deps.tolist() == [[False, False], [True, False]]
    assert [s.slot for s in p.subgoals] == ["b_done", "a_done"]
    assert (
        planner.mission_text(AfterInstr(a, b))
        == "go to the red ball after you pick up the blue key"
    )
    # And: textual order, no dependency
    a, b = goto(), open_()
    p = plan_instrs(AndInstr(a, b))
    assert [s.instr for s in p.subgoals] == [a, b]
    assert not p.deps.any()
    assert valid_order(p, [1, 0]) and valid_order(p, [0, 1])


def test_nested_seq_of_ands():
    a1, a2, b1, b2 = goto(), pickup(), open_(), putnext()
    tree = BeforeInstr(AndInstr(a1, a2), AndInstr(b1, b2))
    p = plan_instrs(tree)
    assert [s.instr for s in p.subgoals] == [a1, a2, b1, b2]
    assert p.kinds.tolist() == [GOTO, PICKUP, OPEN, PUTNEXT]
    expected = np.zeros((4, 4), bool)
    expected[2:, :2] = True  # both b clauses need both a clauses
    assert (p.deps == expected).all()
    assert valid_order(p, [1, 0, 3, 2]) and not valid_order(p, [0, 2, 1, 3])
    # every clause's flag sits on its own connective
    assert [(s.parent, s.slot) for s in p.subgoals] == [
        (tree.instr_a, "a_done"),
        (tree.instr_a, "b_done"),
        (tree.instr_b, "a_done"),
        (tree.instr_b, "b_done"),
    ]
    text = planner.mission_text(tree)
    assert text == (
        "go to the red ball and pick up the blue key, then open the green door and "
        "put the yellow box next to the purple ball"
    )
    assert vocab.detokenize(vocab.tokenize(text, vocab.MAX_PROMPT_LEN)) == text
    # After of (And, clause): the clause first, then both And clauses
    c, d1, d2 = pickup(), goto(), open_()
    p = plan_instrs(AfterInstr(AndInstr(d1, d2), c))
    assert [s.instr for s in p.subgoals] == [c, d1, d2]
    assert p.deps[:, 0].tolist() == [False, True, True] and p.deps[:, 1:].sum() == 0


def test_predicates_read_the_verifier_flags():
    a, b = goto(), pickup()
    tree = BeforeInstr(a, b)
    p = plan_instrs(tree)
    tree.a_done, tree.b_done = False, False
    assert p.done(False).tolist() == [False, False]
    tree.a_done = "success"
    assert p.done(False).tolist() == [True, False]
    tree.b_done = "continue"
    assert p.current(p.done(False)) == 1
    # a single clause: the mission's own success
    single = plan_instrs(goto())
    assert single.done(False).tolist() == [False] and single.done(True).tolist() == [True]


def test_unknown_instruction_is_a_loud_error():
    class Weird:
        pass

    with pytest.raises(TypeError, match="cannot plan instruction Weird"):
        plan_instrs(Weird())
    node = BeforeInstr.__new__(BeforeInstr)  # a connective holding something unknown
    node.instr_a, node.instr_b = goto(), Weird()
    with pytest.raises(TypeError, match="cannot plan instruction Weird"):
        plan_instrs(node)


# Levels of every instruction structure: a clause, And, Before, After, nested Seq(And, And).
LEVELS = {
    "BabyAI-GoToObj-v0": [0, 1],
    "BabyAI-PutNextLocal-v0": [0, 1],
    "BabyAI-OpenDoorsOrderN4-v0": [0, 1, 2],  # After / Before of open clauses
    "BabyAI-MoveTwoAcrossS5N2-v0": [1, 2],  # Before of putnext clauses
    "BabyAI-GoToSeq-v0": [0, 2, 4],
    "BabyAI-SynthSeq-v0": [1, 2],
    "BabyAI-MiniBossLevel-v0": [0, 1, 2],  # a clause, After(And, And), Before(And, And)
    "BabyAI-BossLevel-v0": [4, 7],  # Before(And, And), Before(clause, And)
}


@pytest.mark.parametrize("level_id", sorted(LEVELS))
def test_mission_text_and_completion_on_bot_episodes(level_id, run_bot):
    runner = EpisodeRunner(level_id, ties=False)
    for seed in LEVELS[level_id]:
        infos = run_bot(runner, seed)
        env, plan = runner.env, runner.plan
        # the planner's texts are the verifier's: the mission is rebuilt exactly
        assert planner.mission_text(env.instrs) == env.mission
        for text in plan.texts:
            assert text in env.mission
        assert runner.success, f"the bot failed {level_id} seed {seed}"
        # all clauses complete, in a valid order, exactly at the step the level succeeds
        assert runner.done.all()
        last = len(infos)
        assert runner.completed_at.max() == last
        assert valid_order(plan, np.argsort(runner.completed_at, kind="stable"))
        for j, i in zip(*np.nonzero(plan.deps), strict=True):
            assert runner.completed_at[j] >= runner.completed_at[i]
        # before the last step, the mission was never complete
        assert all(not info["success"] for info in infos[:-1]) and infos[-1]["success"]


def test_hand_written_mission_on_a_real_level():
    """A mission no level generates (After of an And), installed into a real level: the
    bot solves it and the predicates fire in a valid order, exactly at success."""
    env = levels.make_env("BabyAI-GoToLocalS8N7-v0")
    levels.quiet_reset(env, 3)
    objs = [o for o in env.grid.grid if o is not None and o.type in ("ball", "box", "key")]
    descs = [ObjDesc(o.type, o.color) for o in objs]
    descs = [d for d in descs if len(d.find_matching_objs(env)[0]) == 1][:3]
    assert len(descs) == 3
    tree = AfterInstr(AndInstr(GoToInstr(descs[0]), GoToInstr(descs[1])), GoToInstr(descs[2]))
    tree.reset_verifier(env)
    env.instrs = tree
    p = plan_instrs(tree)
    assert p.subgoals[0].instr is tree.instr_b
    bot = BabyAIBot(env)
    done_at = np.full(3, -1)
    for t in range(200):
        _, reward, term, trunc, _ = env.step(bot.replan())
        now = p.done(term and reward > 0)
        done_at[(done_at < 0) & now] = t
        if term or trunc:
            break
    assert term and reward > 0
    assert (done_at >= 0).all() and done_at.max() == t
    assert valid_order(p, np.argsort(done_at, kind="stable"))
