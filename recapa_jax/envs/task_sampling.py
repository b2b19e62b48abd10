"""Drawing tasks inside jit: subgoal arrays, dependency DAG and prompt tokens.

All arrays have the static subgoal capacity S = ``config.max_horizon``; entries at
index >= ``num_subgoals`` are padding (kind -1).
"""

from __future__ import annotations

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


def _compact(tokens):
    """Move non-pad tokens to the front, keeping their order. [L] -> [L]."""
    order = jnp.argsort(tokens == 0, stable=True)
    return tokens[order]


def sample_task(key, config: EnvConfig, obj_type, initial_rec) -> Task:
    """Draw a task for a scene.

    Args:
      key: PRNG key.
      config: static environment configuration.
      obj_type: [N] int32 object type per slot, -1 where the slot is empty.
      initial_rec: [N] int32 receptacle each object starts in.
    Returns:
      a :class:`Task` with S = config.max_horizon.
    """
    S = config.max_horizon
    k_h, k_clauses = jax.random.split(key)
    horizon = jax.random.randint(k_h, (), config.min_horizon, config.max_horizon + 1)
    present = obj_type >= 0
    allowed = np.zeros(len(tasks.FAMILIES), dtype=bool)
    allowed[list(config.family_ids)] = True
    fam_size = jnp.asarray(tasks.FAMILY_SIZE)
    put_mask = jnp.asarray(tasks.PUT_TARGET_MASK)
    if config.templates == "train":
        t_lo, t_hi = 0, tasks.NUM_TRAIN_TEMPLATES
    elif config.templates == "eval":
        t_lo, t_hi = tasks.NUM_TRAIN_TEMPLATES, tasks.NUM_TEMPLATES
    else:
        t_lo, t_hi = 0, tasks.NUM_TEMPLATES

    def clause_step(carry, key_c):
        used, sg = carry
        kf, kx, ky, kr, kt = jax.random.split(key_c, 5)
        remaining = horizon - used
        ok = jnp.asarray(allowed) & (fam_size <= remaining)
        # If only two-subgoal families are allowed and one subgoal remains, fall
        # back to pick_place so every horizon is reachable.
        ok = jnp.where(ok.any(), ok, jnp.arange(len(tasks.FAMILIES)) == tasks.PICK_PLACE)
        active = remaining > 0
        fam = jax.random.choice(kf, len(tasks.FAMILIES), p=ok / ok.sum())
        x = jax.random.choice(kx, obj_type.shape[0], p=present / present.sum())
        y_p = present & (jnp.arange(obj_type.shape[0]) != x)
        y = jax.random.choice(ky, obj_type.shape[0], p=y_p / y_p.sum())
        r_ok = put_mask[fam] & (jnp.arange(len(scene.FIXTURES)) != initial_rec[x])
        r_ok = r_ok & (jnp.arange(len(scene.FIXTURES)) != initial_rec[y]) | (
            r_ok & (fam != tasks.PICK_TWO)
        )
        r_ok = jnp.where(r_ok.any(), r_ok, put_mask[fam] | (fam == tasks.EXAMINE_F))
        r = jax.random.choice(kr, len(scene.FIXTURES), p=r_ok / r_ok.sum())
        template = jax.random.randint(kt, (), t_lo, t_hi)
        first_kind = jnp.array(
            [tasks.PUT, tasks.EXAMINE, tasks.CLEAN, tasks.HEAT, tasks.COOL, tasks.PUT]
        )[fam]
        two = fam_size[fam] == 2
        kinds2 = jnp.stack([first_kind, jnp.where(two, tasks.PUT, -1)])
        objs2 = jnp.stack([x, jnp.where(fam == tasks.PICK_TWO, y, x)])
        recs2 = jnp.stack([jnp.where(first_kind == tasks.PUT, r, -1), jnp.where(two, r, -1)])
        kind_arr, obj_arr, rec_arr, fam_arr, clause_arr, n_clauses = sg
        idx = used + jnp.arange(2)
        write = active & (jnp.arange(2) < fam_size[fam])
        idx = jnp.where(write, idx, S)  # out of range -> dropped
        kind_arr = kind_arr.at[idx].set(kinds2, mode="drop")
        obj_arr = obj_arr.at[idx].set(objs2, mode="drop")
        rec_arr = rec_arr.at[idx].set(recs2, mode="drop")
        fam_arr = fam_arr.at[idx].set(fam, mode="drop")
        clause_arr = clause_arr.at[idx].set(n_clauses, mode="drop")
        clause_tokens = _replace_placeholders(
            jnp.asarray(tasks.TEMPLATE_TOKENS)[fam, template],
            jnp.asarray(tasks.OBJ_TOKEN)[obj_type[x]],
            jnp.asarray(tasks.OBJ_TOKEN)[obj_type[y]],
            jnp.asarray(tasks.REC_TOKEN)[r],
        )
        sep = jnp.where(n_clauses > 0, tasks.WORD_ID[tasks.THEN], 0)
        clause_tokens = jnp.where(active, jnp.concatenate([sep[None], clause_tokens]), 0)
        new_used = used + jnp.where(active, fam_size[fam], 0)
        sg = (kind_arr, obj_arr, rec_arr, fam_arr, clause_arr, n_clauses + active.astype(jnp.int32))
        return (new_used, sg), (clause_tokens, jnp.where(active, template, -1))

    init = (
        jnp.int32(0),
        (
            -jnp.ones(S, jnp.int32),
            jnp.zeros(S, jnp.int32),
            -jnp.ones(S, jnp.int32),
            -jnp.ones(S, jnp.int32),
            -jnp.ones(S, jnp.int32),
            jnp.int32(0),
        ),
    )
    (_, sg), (clause_tokens, templates_used) = jax.lax.scan(
        clause_step, init, jax.random.split(k_clauses, S)
    )
    kind, obj, rec, family, clause, _ = sg
    valid = kind >= 0
    i = jnp.arange(S)
    same_obj = obj[:, None] == obj[None, :]
    earlier_clause = clause[None, :] < clause[:, None]
    deps = valid[:, None] & valid[None, :] & (i[None, :] < i[:, None]) & (same_obj | earlier_clause)
    prompt = _compact(clause_tokens.reshape(-1))
    sub_tok = jnp.asarray(tasks.SUBGOAL_TEMPLATE_TOKENS)[jnp.maximum(kind, 0)]
    sub_tok = _replace_placeholders(
        sub_tok,
        jnp.asarray(tasks.OBJ_TOKEN)[obj_type[obj][:, None]],
        0,
        jnp.asarray(tasks.REC_TOKEN)[jnp.maximum(rec, 0)][:, None],
    )
    sub_tok = jnp.where(valid[:, None], sub_tok, 0)
    # clause templates are per clause; spread to subgoals
    template = jnp.where(valid, templates_used[jnp.maximum(clause, 0)], -1)
    return Task(
        kind=kind,
        obj=obj,
        rec=rec,
        family=family,
        clause=clause,
        deps=deps,
        num_subgoals=valid.sum().astype(jnp.int32),
        prompt_tokens=prompt,
        subgoal_tokens=sub_tok,
        template=template,
    )
