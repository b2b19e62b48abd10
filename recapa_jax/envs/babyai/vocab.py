"""A fixed vocabulary over BabyAI's mission grammar, and the tokenizer.

The grammar (minigrid ``envs/babyai/core/verifier.py`` ``surface`` methods and
``levelgen.py``):

- object description: ``the|a [COLOUR] TYPE [LOCATION]`` with TYPE one of
  ``box ball key door`` or ``object`` (no type), LOCATION one of ``in front of
  you``, ``behind you``, ``on your left``, ``on your right``;
- clauses: ``go to DESC``, ``pick up DESC``, ``open DESC``, ``put DESC next to DESC``;
- connectors: ``C and C``, ``X, then Y``, ``X after you Y`` (X, Y a clause or an
  ``and`` of two clauses).

The vocabulary lists every word those rules can produce (colours, types and
locations are read from minigrid's own constants, so it follows the pinned
version). Id 0 is padding; ``","`` is a token of its own. A word outside the
vocabulary is an error, never a silent ``<unk>``.

Length bounds follow from the grammar: a description has at most 7 words
(``the red ball in front of you``), a clause at most 17 (``put DESC next to
DESC``), a mission at most 72 (two ``and``s of two ``put`` clauses joined by
``, then`` or ``after you``), and at most 4 clauses.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from minigrid.core.constants import COLOR_NAMES
from minigrid.envs.babyai.core.verifier import LOC_NAMES, OBJ_TYPES

PAD = 0
PAD_WORD = "<pad>"

LOCATION_PHRASES = {  # an ``ObjDesc.loc`` -> its words, as the verifier writes them
    "front": ("in", "front", "of", "you"),
    "behind": ("behind", "you"),
    "left": ("on", "your", "left"),
    "right": ("on", "your", "right"),
}
if set(LOCATION_PHRASES) != set(LOC_NAMES):  # pragma: no cover - a minigrid change
    raise ImportError(f"minigrid's LOC_NAMES {LOC_NAMES} changed; update LOCATION_PHRASES")


def _words() -> tuple[str, ...]:
    words = [PAD_WORD, "go", "to", "pick", "up", "open", "put", "next", "the", "a"]
    words += list(COLOR_NAMES)
    words += list(OBJ_TYPES) + ["object"]
    for phrase in LOCATION_PHRASES.values():
        words += [w for w in phrase if w not in words]
    words += [",", "then", "after", "and"]  # "you" of "after you" is already in
    if len(set(words)) != len(words):  # pragma: no cover
        raise AssertionError(f"duplicate words in the BabyAI vocabulary: {words}")
    return tuple(words)


WORDS: tuple[str, ...] = _words()
WORD_ID: dict[str, int] = {w: i for i, w in enumerate(WORDS)}
VOCAB_SIZE = len(WORDS)

MAX_DESC_LEN = 2 + max(len(p) for p in LOCATION_PHRASES.values()) + 1  # article colour type loc
MAX_SUBGOAL_LEN = 1 + MAX_DESC_LEN + 2 + MAX_DESC_LEN  # put DESC next to DESC
MAX_AND_LEN = 2 * MAX_SUBGOAL_LEN + 1
MAX_PROMPT_LEN = 2 * MAX_AND_LEN + 2  # ", then" / "after you"
MAX_SUBGOALS = 4


def split_words(text: str) -> list[str]:
    """``"go to the red ball, then open a door"`` -> words, ``","`` a word of its own."""
    return text.lower().replace(",", " , ").split()


def tokenize(text: str, length: int) -> np.ndarray:
    """Text -> [length] int32 token ids, 0-padded.

    Raises ``ValueError`` for a word outside the vocabulary (naming the word and the
    text) or for a text longer than ``length`` words.
    """
    words = split_words(text)
    unknown = [w for w in words if w not in WORD_ID or w == PAD_WORD]
    if unknown:
        raise ValueError(
            f"word(s) {sorted(set(unknown))} of {text!r} are not in the BabyAI vocabulary "
            f"({VOCAB_SIZE - 1} words: {list(WORDS[1:])})"
        )
    if len(words) > length:
        raise ValueError(f"{text!r} has {len(words)} words, more than the length {length}")
    out = np.zeros(length, np.int32)
    out[: len(words)] = [WORD_ID[w] for w in words]
    return out


def tokenize_many(texts: Sequence[str], rows: int, length: int) -> np.ndarray:
    """Texts -> [rows, length] int32 (rows beyond ``len(texts)`` are padding)."""
    if len(texts) > rows:
        raise ValueError(f"{len(texts)} texts do not fit {rows} rows: {list(texts)}")
    out = np.zeros((rows, length), np.int32)
    for i, t in enumerate(texts):
        out[i] = tokenize(t, length)
    return out


def detokenize(tokens) -> str:
    """[L] token ids -> text (padding dropped, ``" ,"`` rejoined)."""
    words = [WORDS[int(i)] for i in np.asarray(tokens).reshape(-1) if int(i) != PAD]
    return " ".join(words).replace(" ,", ",")
