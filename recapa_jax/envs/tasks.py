"""Task grammar: object types, subgoal kinds, task families, prompt templates.

A *task* is a chain of family instances joined by "then"; each family instance
expands into one or two *subgoals*. The number of subgoals is the task's horizon.

Subgoal kinds (what must hold for the subgoal to be complete):

- ``PUT(x, r)``     object x rests in receptacle r (and r is closed if openable);
- ``CLEAN(x)``      x has been washed (in the sink with the faucet on), faucet off;
- ``HEAT(x)``       x has been heated (on the stove with the knob on), knob off;
- ``COOL(x)``       x has been cooled (in the fridge with the lid closed);
- ``EXAMINE(x)``    x has been held under the switched-on lamp, lamp off.

Families (after ALFWorld's six) and their subgoal expansions:

=============  ==========================  ========
family         subgoals                    count
=============  ==========================  ========
pick_place     PUT(x, r)                   1
examine        EXAMINE(x)                  1
clean          CLEAN(x), PUT(x, r)         2
heat           HEAT(x), PUT(x, r)          2
cool           COOL(x), PUT(x, r)          2
pick_two       PUT(x, r), PUT(y, r)        2
=============  ==========================  ========

Prompts are token-id sequences built from paraphrase templates (several per
family); templates with index >= ``num_train_templates`` are held out for
evaluation. Everything a reset needs is sampled with ``jax.random`` so tasks can
be drawn inside jit.
"""

from __future__ import annotations

import numpy as np

from recapa_jax.envs import scene

OBJECT_TYPES = ("apple", "milk", "cup", "pot", "plate", "egg", "lettuce", "mug")
NUM_OBJECT_TYPES = len(OBJECT_TYPES)

PUT, CLEAN, HEAT, COOL, EXAMINE = range(5)

FAMILIES = ("pick_place", "examine", "clean", "heat", "cool", "pick_two")
PICK_PLACE, EXAMINE_F, CLEAN_F, HEAT_F, COOL_F, PICK_TWO = range(6)
FAMILY_SIZE = np.array([1, 1, 2, 2, 2, 2], dtype=np.int32)

# Receptacles a PUT may target, per family (the place a family processes an
# object is excluded: "clean x and put it in the sink" would be degenerate).
_PUT_TARGETS = {
    PICK_PLACE: scene.RECEPTACLES,
    CLEAN_F: (scene.FRIDGE, scene.DRAWER, scene.STOVE, scene.TABLE),
    HEAT_F: (scene.FRIDGE, scene.DRAWER, scene.SINK, scene.TABLE),
    COOL_F: (scene.DRAWER, scene.SINK, scene.STOVE, scene.TABLE),
    PICK_TWO: (scene.FRIDGE, scene.DRAWER, scene.TABLE),
    EXAMINE_F: (scene.TABLE,),  # unused
}
PUT_TARGET_MASK = np.zeros((len(FAMILIES), len(scene.FIXTURES)), dtype=bool)
for _f, _targets in _PUT_TARGETS.items():
    PUT_TARGET_MASK[_f, list(_targets)] = True

# ---------------------------------------------------------------- vocabulary --
PAD, BOS, EOS, THEN, OBJ, OBJ2, REC = "<pad>", "<bos>", "<eos>", "then", "<obj>", "<obj2>", "<rec>"
_WORDS = """
put place move the a in into on onto and it them both clean wash rinse heat warm
cook cool chill examine look at inspect under with lamp light first then after that
take pick up some two cold hot clean_adj to sink stove fridge drawer table this of
desk turn off down things
""".split()
VOCAB = tuple(dict.fromkeys((PAD, BOS, EOS, OBJ, OBJ2, REC, *_WORDS, *OBJECT_TYPES)))
WORD_ID = {w: i for i, w in enumerate(VOCAB)}
VOCAB_SIZE = len(VOCAB)
OBJ_TOKEN = np.array([WORD_ID[o] for o in OBJECT_TYPES], dtype=np.int32)
REC_TOKEN = np.array([WORD_ID[f] for f in scene.FIXTURES], dtype=np.int32)

# Paraphrase templates per family; <obj>, <obj2>, <rec> are placeholders.
_TEMPLATES = {
    PICK_PLACE: [
        "put the <obj> in the <rec>",
        "place a <obj> on the <rec>",
        "move the <obj> to the <rec>",
        "take the <obj> and put it in the <rec>",  # held out
    ],
    EXAMINE_F: [
        "examine the <obj> under the lamp",
        "look at the <obj> with the desk lamp",
        "inspect the <obj> under the light",
        "pick up the <obj> and examine it with the lamp",  # held out
    ],
    CLEAN_F: [
        "clean the <obj> and put it in the <rec>",
        "wash a <obj> then place it on the <rec>",
        "rinse the <obj> and move it to the <rec>",
        "put a clean_adj <obj> in the <rec>",  # held out
    ],
    HEAT_F: [
        "heat the <obj> and put it in the <rec>",
        "warm a <obj> then place it on the <rec>",
        "cook the <obj> and move it to the <rec>",
        "put a hot <obj> in the <rec>",  # held out
    ],
    COOL_F: [
        "cool the <obj> and put it in the <rec>",
        "chill a <obj> then place it on the <rec>",
        "cool down the <obj> and move it to the <rec>",
        "put a cold <obj> in the <rec>",  # held out
    ],
    PICK_TWO: [
        "put the <obj> and the <obj2> in the <rec>",
        "place both the <obj> and the <obj2> on the <rec>",
        "move the <obj> and the <obj2> to the <rec>",
        "take two things the <obj> and the <obj2> to the <rec>",  # held out
    ],
}
NUM_TEMPLATES = 4
NUM_TRAIN_TEMPLATES = 3
CLAUSE_LEN = 12  # tokens per family clause, padded

_SUBGOAL_TEXT = {
    PUT: "put the <obj> in the <rec>",
    CLEAN: "clean the <obj> in the sink",
    HEAT: "heat the <obj> on the stove",
    COOL: "cool the <obj> in the fridge",
    EXAMINE: "examine the <obj> under the lamp",
}
SUBGOAL_TEXT_LEN = 8


def _encode(text: str, length: int) -> np.ndarray:
    ids = [WORD_ID[w] for w in text.split()]
    if len(ids) > length:
        raise ValueError(f"template {text!r} longer than {length} tokens")
    return np.array(ids + [0] * (length - len(ids)), dtype=np.int32)


for _v in _TEMPLATES.values():
    assert len(_v) == NUM_TEMPLATES
TEMPLATE_TOKENS = np.stack(
    [np.stack([_encode(t, CLAUSE_LEN) for t in _TEMPLATES[f]]) for f in range(len(FAMILIES))]
)  # [F, NUM_TEMPLATES, CLAUSE_LEN]
SUBGOAL_TEMPLATE_TOKENS = np.stack([_encode(_SUBGOAL_TEXT[k], SUBGOAL_TEXT_LEN) for k in range(5)])


def episode_family(family):
    """The task family of an episode: the family of its first clause.

    family [..., S] int (per subgoal, -1 = none) -> [...]. The one definition used by the
    success summaries, the metrics' ``category`` context and the episode tables.
    """
    return family[..., 0]
