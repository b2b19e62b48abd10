"""Drawing tasks inside jit: subgoal arrays, dependency DAG and prompt tokens.

All arrays have the static subgoal capacity S = ``config.max_horizon``; entries at
index >= ``num_subgoals`` are padding (kind -1).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from recapa_jax.envs import scene, tasks
from recapa_jax.envs.config import EnvConfig


@struct.dataclass
class Task:
    """One task. Shapes: S subgoals, Lp prompt tokens, Ls subgoal-text tokens.

    - ``kind`` [S] int32 subgoal kind (tasks.PUT..EXAMINE), -1 = padding
    - ``obj`` [S] int32 object slot the subgoal is about
    - ``rec`` [S] int32 target receptacle (fixture id) of a PUT, else -1
    - ``family`` [S] int32 family of the clause the subgoal came from
    - ``clause`` [S] int32 index of that clause in the prompt
    - ``deps`` [S, S] bool: deps[j, i] = subgoal j needs subgoal i first
    - ``num_subgoals`` [] int32 (the horizon)
    - ``prompt_tokens`` [Lp] int32, ``subgoal_tokens`` [S, Ls] int32
    - ``template`` [S] int32 paraphrase used by each clause
    """

    kind: jax.Array
    obj: jax.Array
    rec: jax.Array
    family: jax.Array
    clause: jax.Array
    deps: jax.Array
    num_subgoals: jax.Array
    prompt_tokens: jax.Array
    subgoal_tokens: jax.Array
    template: jax.Array


def _replace_placeholders(tokens, obj_tok, obj2_tok, rec_tok):
    tokens = jnp.where(tokens == tasks.WORD_ID[tasks.OBJ], obj_tok, tokens)
    tokens = jnp.where(tokens == tasks.WORD_ID[tasks.OBJ2], obj2_tok, tokens)
    return jnp.where(tokens == tasks.WORD_ID[tasks.REC], rec_tok, tokens)


_TEMPLATE_RANGE = {  # paraphrase indices [lo, hi) per ``EnvConfig.templates``
    "train": (0, tasks.NUM_TRAIN_TEMPLATES),
    "eval": (tasks.NUM_TRAIN_TEMPLATES, tasks.NUM_TEMPLATES),
    "all": (0, tasks.NUM_TEMPLATES),
}
_FIRST_KIND = np.array(
    [tasks.PUT, tasks.EXAMINE, tasks.CLEAN, tasks.HEAT, tasks.COOL, tasks.PUT], np.int32
)


def _draw_clause(key, remaining, config: EnvConfig, obj_type, initial_rec):
    """One clause with ``remaining`` subgoals left to fill: (family, object slots x and y,
    target receptacle r, template), all [] int32."""
    kf, kx, ky, kr, kt = jax.random.split(key, 5)
    n_fam, n_fix, n = len(tasks.FAMILIES), len(scene.FIXTURES), obj_type.shape[0]
    allowed = np.isin(tasks.FAMILIES, config.families)
    ok = jnp.asarray(allowed) & (jnp.asarray(tasks.FAMILY_SIZE) <= remaining)
    # If only two-subgoal families are allowed and one subgoal remains, fall
    # back to pick_place so every horizon is reachable.
    ok = jnp.where(ok.any(), ok, jnp.arange(n_fam) == tasks.PICK_PLACE)
    fam = jax.random.choice(kf, n_fam, p=ok / ok.sum())
    present = obj_type >= 0
    x = jax.random.choice(kx, n, p=present / present.sum())
    y_p = present & (jnp.arange(n) != x)
    y = jax.random.choice(ky, n, p=y_p / y_p.sum())
    put_mask = jnp.asarray(tasks.PUT_TARGET_MASK)
    r_ok = put_mask[fam] & (jnp.arange(n_fix) != initial_rec[x])
    r_ok = r_ok & (jnp.arange(n_fix) != initial_rec[y]) | (r_ok & (fam != tasks.PICK_TWO))
    r_ok = jnp.where(r_ok.any(), r_ok, put_mask[fam] | (fam == tasks.EXAMINE_F))
    r = jax.random.choice(kr, n_fix, p=r_ok / r_ok.sum())
    template = jax.random.randint(kt, (), *_TEMPLATE_RANGE[config.templates])
    return fam, x, y, r, template


def _clause_step(config: EnvConfig, obj_type, initial_rec, horizon, carry, key):
    """One scan step of :func:`sample_task`: while subgoals remain to fill, draw a clause,
    write its one or two subgoals after the ``used`` ones and emit its tokens (after a
    "then") and template; once the horizon is filled, tokens 0 and template -1."""
    used, n_clauses, sg = carry
    fam, x, y, r, template = _draw_clause(key, horizon - used, config, obj_type, initial_rec)
    active = used < horizon
    fam_size = jnp.asarray(tasks.FAMILY_SIZE)[fam]
    first_kind = jnp.asarray(_FIRST_KIND)[fam]
    two = fam_size == 2
    written = {  # the clause's one or two subgoals
        "kind": jnp.stack([first_kind, jnp.where(two, tasks.PUT, -1)]),
        "obj": jnp.stack([x, jnp.where(fam == tasks.PICK_TWO, y, x)]),
        "rec": jnp.stack([jnp.where(first_kind == tasks.PUT, r, -1), jnp.where(two, r, -1)]),
        "family": fam,
        "clause": n_clauses,
    }
    write = active & (jnp.arange(2) < fam_size)
    idx = jnp.where(write, used + jnp.arange(2), config.max_horizon)  # out of range: dropped
    sg = {k: v.at[idx].set(written[k], mode="drop") for k, v in sg.items()}
    obj_tok, rec_tok = jnp.asarray(tasks.OBJ_TOKEN), jnp.asarray(tasks.REC_TOKEN)
    words = obj_tok[obj_type[x]], obj_tok[obj_type[y]], rec_tok[r]
    tokens = _replace_placeholders(jnp.asarray(tasks.TEMPLATE_TOKENS)[fam, template], *words)
    sep = jnp.where(n_clauses > 0, tasks.WORD_ID[tasks.THEN], 0)
    tokens = jnp.where(active, jnp.concatenate([sep[None], tokens]), 0)
    carry = (used + jnp.where(active, fam_size, 0), n_clauses + active.astype(jnp.int32), sg)
    return carry, (tokens, jnp.where(active, template, -1))


def sample_task(key, config: EnvConfig, obj_type, initial_rec) -> Task:
    """Draw a task (S = ``config.max_horizon``) for a scene: ``obj_type`` [N] int32 object
    type per slot (-1 where the slot is empty), ``initial_rec`` [N] int32 the receptacle
    each object starts in."""
    S = config.max_horizon
    k_h, k_clauses = jax.random.split(key)
    horizon = jax.random.randint(k_h, (), config.min_horizon, config.max_horizon + 1)
    step = functools.partial(_clause_step, config, obj_type, initial_rec, horizon)
    none = -jnp.ones(S, jnp.int32)
    sg = {"kind": none, "obj": jnp.zeros(S, jnp.int32), "rec": none, "family": none, "clause": none}
    (_, _, sg), (clause_tokens, templates_used) = jax.lax.scan(
        step, (jnp.int32(0), jnp.int32(0), sg), jax.random.split(k_clauses, S)
    )
    kind, obj, rec, clause = sg["kind"], sg["obj"], sg["rec"], sg["clause"]
    valid = kind >= 0
    # j needs an earlier i when both are about the same object or i's clause comes first
    related = (obj[:, None] == obj) | (clause < clause[:, None])
    deps = valid[:, None] & valid & jnp.tri(S, k=-1, dtype=bool) & related
    sub_tok = _replace_placeholders(
        jnp.asarray(tasks.SUBGOAL_TEMPLATE_TOKENS)[jnp.maximum(kind, 0)],
        jnp.asarray(tasks.OBJ_TOKEN)[obj_type[obj][:, None]],
        0,
        jnp.asarray(tasks.REC_TOKEN)[jnp.maximum(rec, 0)][:, None],
    )
    prompt = clause_tokens.reshape(-1)
    return Task(
        **sg,  # kind, obj, rec, family, clause
        deps=deps,
        num_subgoals=valid.sum().astype(jnp.int32),
        prompt_tokens=prompt[jnp.argsort(prompt == 0, stable=True)],  # pads last, order kept
        subgoal_tokens=jnp.where(valid[:, None], sub_tok, 0),
        # clause templates are per clause; spread to subgoals
        template=jnp.where(valid, templates_used[jnp.maximum(clause, 0)], -1),
    )
