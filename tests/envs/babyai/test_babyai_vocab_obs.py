"""Vocabulary over the whole mission grammar, tokenizer errors, level ids, the
observation layout, and the constants shared with the rest of the project."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from minigrid.core.constants import COLOR_NAMES, COLOR_TO_IDX, OBJECT_TO_IDX
from minigrid.envs.babyai.core.verifier import (
    LOC_NAMES,
    OBJ_TYPES,
    AfterInstr,
    AndInstr,
    BeforeInstr,
    GoToInstr,
    ObjDesc,
    OpenInstr,
    PickupInstr,
    PutNextInstr,
)

from recapa_jax.envs import taxonomy
from recapa_jax.envs.babyai import episode, levels, obs, planner, vocab
from recapa_jax.models import grid_encoder


def all_descs():
    """Every object description the grammar allows, resolved to 1 and to 2 objects."""
    for typ, color, loc in itertools.product(
        [*OBJ_TYPES, None], [None, *COLOR_NAMES], [None, *LOC_NAMES]
    ):
        for n in (1, 2):
            d = ObjDesc(typ, color, loc)
            d.obj_set = [object()] * n
            yield d


def test_vocabulary_covers_every_clause_and_connective():
    seen = set()
    descs = list(all_descs())
    for d in descs:
        for instr in [GoToInstr(d)]:
            seen.update(vocab.split_words(planner.clause_text(instr)))
        if d.type != "door":
            seen.update(vocab.split_words(planner.clause_text(PickupInstr(d))))
        else:
            seen.update(vocab.split_words(planner.clause_text(OpenInstr(d))))
    seen.update(
        vocab.split_words(
            planner.mission_text(BeforeInstr(GoToInstr(descs[0]), GoToInstr(descs[0])))
        )
    )
    seen.update(
        vocab.split_words(
            planner.mission_text(AfterInstr(GoToInstr(descs[0]), GoToInstr(descs[0])))
        )
    )
    seen.update(
        vocab.split_words(planner.mission_text(AndInstr(GoToInstr(descs[0]), GoToInstr(descs[0]))))
    )
    move = ObjDesc("ball", "red")
    seen.update(vocab.split_words(planner.clause_text(PutNextInstr(move, descs[0]))))
    assert seen == set(vocab.WORDS[1:]), sorted(set(vocab.WORDS[1:]) ^ seen)
    assert vocab.WORDS[0] == "<pad>" and vocab.PAD == 0
    assert vocab.VOCAB_SIZE == 34


def test_grammar_length_bounds_are_tight():
    def longest():
        d = ObjDesc("ball", "red", "front")
        d.obj_set = [object()]
        return d

    put = PutNextInstr(ObjDesc("box", "grey", "front"), longest())
    put.desc_move.obj_set = [object()]
    assert len(vocab.split_words(planner.clause_text(put))) == vocab.MAX_SUBGOAL_LEN == 17
    both = AndInstr(put, put)
    for seq in (BeforeInstr(both, both), AfterInstr(both, both)):
        text = planner.mission_text(seq)
        assert len(vocab.split_words(text)) == vocab.MAX_PROMPT_LEN == 72
        tok = vocab.tokenize(text, vocab.MAX_PROMPT_LEN)
        assert (tok > 0).all() and vocab.detokenize(tok) == text
    assert len(planner.plan_instrs(BeforeInstr(both, both)).subgoals) == vocab.MAX_SUBGOALS


def test_tokenizer_errors_are_loud():
    with pytest.raises(ValueError, match=r"\['banana'\].*not in the BabyAI vocabulary"):
        vocab.tokenize("go to the banana", 10)
    with pytest.raises(ValueError, match="more than the length 3"):
        vocab.tokenize("go to the red ball", 3)
    with pytest.raises(ValueError, match="not in the BabyAI vocabulary"):
        vocab.tokenize("go to <pad>", 10)
    with pytest.raises(ValueError, match="do not fit 1 rows"):
        vocab.tokenize_many(["open the door", "open the door"], 1, 5)
    tok = vocab.tokenize("go to the red ball, then open a door", 12)
    assert tok.dtype == np.int32 and tok.shape == (12,) and tok[-1] == 0
    assert vocab.detokenize(tok) == "go to the red ball, then open a door"


def test_level_ids():
    ids = levels.list_levels()
    assert len(ids) > 90 and all(i.startswith("BabyAI-") for i in ids)
    assert levels.check_level("BabyAI-BossLevel-v0") == "BabyAI-BossLevel-v0"
    with pytest.raises(ValueError, match=r"BabyAI-BossLevel-v0.*list_levels\(\)"):
        levels.check_level("BabyAI-BosLevel-v0")
    with pytest.raises(ValueError, match="unknown BabyAI level id 'CartPole-v1'"):
        levels.check_level("CartPole-v1")
    with pytest.raises(ValueError, match="list_levels"):
        episode.EpisodeRunner("BabyAI-NoSuchLevel-v9")


def test_observation_layout():
    env = levels.make_env("BabyAI-PickupDist-v0")
    raw = levels.quiet_reset(env, 0)
    o = obs.encode_obs(raw, env)
    assert o.shape == (obs.OBS_SIZE,) == (150,) and o.dtype == np.float32
    image, d, ct, cc = obs.split_obs(o)
    assert (image == raw["image"]).all() and d == raw["direction"]
    assert ct == OBJECT_TO_IDX["empty"] and cc == 0
    # carry something: the carried id and colour show, and so does the agent's own cell
    ball = next(c for c in env.grid.grid if c is not None and c.type in ("ball", "box", "key"))
    env.carrying = ball
    o = obs.encode_obs(env.gen_obs(), env)
    _, _, ct, cc = obs.split_obs(o)
    assert ct == OBJECT_TO_IDX[ball.type] and cc == COLOR_TO_IDX[ball.color]
    i = obs.VIEW_SIZE // 2, obs.VIEW_SIZE - 1
    assert obs.split_obs(o)[0][i[0], i[1], 0] == OBJECT_TO_IDX[ball.type]
    oh = obs.one_hot_obs(np.stack([o, o]))
    assert oh.shape == (2, 49 * 20 + 4 + 11 + 6)
    assert np.allclose(oh.reshape(2, -1)[:, : 49 * 20].reshape(2, 49, 20).sum(-1), 3)
    with pytest.raises(ValueError, match="observation size 10"):
        obs.split_obs(np.zeros(10))
    assert obs.ACTION_NAMES == ("left", "right", "forward", "pickup", "drop", "toggle", "done")


def test_shared_constants_match_the_rest_of_the_project():
    # the failure taxonomy: same ids, same names
    assert episode.TAGS == taxonomy.TAGS
    assert (episode.SUBGOAL_ORDERING, episode.ENTITY_GROUNDING) == (
        taxonomy.SUBGOAL_ORDERING,
        taxonomy.ENTITY_GROUNDING,
    )
    assert (episode.PREMATURE_TERMINATION, episode.LOOPING, episode.NONE) == (
        taxonomy.PREMATURE_TERMINATION,
        taxonomy.LOOPING,
        taxonomy.NONE,
    )
    assert (episode.TIMEOUT, episode.NUM_TAGS) == (taxonomy.TIMEOUT, taxonomy.NUM_TAGS) == (4, 5)
    assert episode.LOOP_REPEATS == taxonomy.LOOP_REPEATS
    flags = np.array([5, -1, 5, 2, 9])
    assert episode.primary_tag(False, flags) == episode.LOOPING
    assert episode.primary_tag(False, np.array([3, -1, 3, -1, 3])) == episode.SUBGOAL_ORDERING
    assert episode.primary_tag(False, np.array([-1, -1, -1, -1, 9])) == episode.TIMEOUT
    assert episode.primary_tag(True, flags) == episode.NONE
    assert episode.primary_tag(False, np.full(5, -1)) == episode.NONE
    assert episode.tag_name(-1) == "untagged" and episode.tag_name(3) == "looping"
    assert episode.tag_name(4) == "timeout"
    # the grid encoder's table sizes
    assert grid_encoder.NUM_OBJECT_IDS == obs.NUM_OBJECT_IDS
    assert grid_encoder.NUM_COLOR_IDS == obs.NUM_COLOR_IDS
    assert grid_encoder.NUM_STATE_IDS == obs.NUM_STATE_IDS
    assert grid_encoder.NUM_DIRECTIONS == obs.NUM_DIRECTIONS
    assert grid_encoder.grid_obs_dim() == obs.OBS_SIZE
