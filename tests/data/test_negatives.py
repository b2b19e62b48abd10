"""Hard negatives: shapes under jit / vmap, determinism, the definitions on hand-written
windows, the subgoal level against Task.deps, and replays in the MJX environment
showing that each kind is what it claims.

The replays use one compiled function (a scripted policy through ``rollout.make_runner``,
vmapped over scripts) called twice with the same batch size: once with empty scripts
(the oracle plays: expert episodes) and once with corrupted expert episodes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax import envs, rollout
from recapa_jax.data import negatives as neg
from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs import scene, skills, tasks
from recapa_jax.envs.task_sampling import sample_task

A = skills.encode
OBJ = {name: i for i, name in enumerate(tasks.OBJECT_TYPES)}
FIX = {name: tasks.NUM_OBJECT_TYPES + i for i, name in enumerate(scene.FIXTURES)}
UNKNOWN = skills.NUM_ACTIONS

# clean the milk (it starts in the sink), then put it on the table
CLEAN_MILK = [
    A(skills.GOTO, FIX["sink"]),
    A(skills.TOGGLE, FIX["sink"]),
    A(skills.TOGGLE, FIX["sink"]),
    A(skills.PICK, OBJ["milk"]),
    A(skills.GOTO, FIX["table"]),
    A(skills.PLACE, FIX["table"]),
]
# put the egg in the fridge
EGG_FRIDGE = [
    A(skills.GOTO, OBJ["egg"]),
    A(skills.PICK, OBJ["egg"]),
    A(skills.GOTO, FIX["fridge"]),
    A(skills.OPEN, FIX["fridge"]),
    A(skills.PLACE, FIX["fridge"]),
    A(skills.CLOSE, FIX["fridge"]),
]


def windows_of(seq, w):
    """Every right-aligned window [len(seq), w] of a sequence, padded with UNKNOWN."""
    seq = np.asarray(seq)
    acts, valid = [], []
    for t in range(len(seq)):
        steps = np.arange(t - w + 1, t + 1)
        ok = steps >= 0
        acts.append(np.where(ok, seq[np.clip(steps, 0, None)], UNKNOWN))
        valid.append(ok)
    return np.asarray(acts, np.int32), np.asarray(valid)


gen = jax.jit(neg.make_hard_negatives, static_argnums=3)
cands = jax.jit(neg.candidates)
sub_gen = jax.jit(neg.make_subgoal_negatives, static_argnums=(4, 5))


# ------------------------------------------------------------------- action level --
def test_shapes_jit_vmap_determinism():
    a, v = windows_of(CLEAN_MILK + EGG_FRIDGE, 4)  # [12, 4]
    x, m = a.reshape(3, 4, 4), v.reshape(3, 4, 4)
    out, kind = gen(jax.random.PRNGKey(0), x, m, 5)
    assert out.shape == (3, 4, 5, 4) and out.dtype == jnp.int32
    assert kind.shape == (3, 4, 5) and kind.dtype == jnp.int32
    assert set(np.unique(kind)) <= {0, 1, 2, 3}
    again, kind2 = gen(jax.random.PRNGKey(0), x, m, 5)
    np.testing.assert_array_equal(out, again)
    np.testing.assert_array_equal(kind, kind2)
    other, _ = gen(jax.random.PRNGKey(1), x, m, 5)
    assert not np.array_equal(out, other)
    # vmap over a leading axis (per-row keys) gives [3, 4, 5, 4] too
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    vout, vkind = jax.jit(jax.vmap(lambda k, y, n: neg.make_hard_negatives(k, y, n, 5)))(keys, x, m)
    assert vout.shape == (3, 4, 5, 4) and vkind.shape == (3, 4, 5)
    e0, _ = gen(keys[0], x[0], m[0], 5)
    np.testing.assert_array_equal(vout[0], e0)
    empty, ek = neg.make_hard_negatives(jax.random.PRNGKey(0), x, m, 0)
    assert empty.shape == (3, 4, 0, 4) and ek.shape == (3, 4, 0)
    with pytest.raises(ValueError, match="same shape"):
        neg.make_hard_negatives(jax.random.PRNGKey(0), x, m[..., :3], 2)
    with pytest.raises(ValueError, match="num_neg"):
        neg.make_hard_negatives(jax.random.PRNGKey(0), x, m, -1)


def test_each_kind_differs_and_padding_untouched():
    a, v = windows_of(CLEAN_MILK + EGG_FRIDGE, 6)
    out, kind = gen(jax.random.PRNGKey(3), a, v, 16)
    out, kind = np.asarray(out), np.asarray(kind)
    assert (kind >= 0).all()
    seen = set(kind.ravel().tolist())
    assert seen == {0, 1, 2, 3}, seen
    differs = (out != a[:, None]) & v[:, None]
    assert differs.any(-1).all(), "every negative changes the window"
    pad_in = np.broadcast_to(np.where(v, 0, a)[:, None], out.shape)
    np.testing.assert_array_equal(np.where(v[:, None], 0, out), pad_in)
    # kinds requested round-robin: with 16 negatives every available kind appears per window
    cand = np.asarray(cands(a, v)).any(-1)  # [B, 4]
    for b in range(len(a)):
        assert set(kind[b].tolist()) == set(np.nonzero(cand[b])[0].tolist())


def test_definitions_on_handwritten_windows():
    names = skills.action_name
    a, v = windows_of(CLEAN_MILK, 4)
    out, kind = gen(jax.random.PRNGKey(0), a, v, 32)
    out, kind = np.asarray(out), np.asarray(kind)
    timing, seqs, logic, action = set(), set(), set(), set()
    for b in range(len(a)):
        for n in range(32):
            pos = tuple(names(x) for x, ok in zip(a[b], v[b], strict=True) if ok)
            new = tuple(names(x) for x, ok in zip(out[b, n], v[b], strict=True) if ok)
            {0: action, 1: timing, 2: logic, 3: seqs}[kind[b, n]].add((pos, new))
    # timing: only the two independent patterns at the sink (switch-off <-> pick)
    assert (
        ("goto sink", "toggle sink", "toggle sink", "pick milk"),
        ("goto sink", "toggle sink", "pick milk", "toggle sink"),
    ) in timing
    for pos, new in timing:
        d = [i for i in range(len(pos)) if pos[i] != new[i]]
        assert len(d) == 2 and d[1] == d[0] + 1
        assert (pos[d[0]], pos[d[1]]) == ("toggle sink", "pick milk")
    # sequence: a dependent adjacent pair reversed
    assert (("goto sink", "toggle sink"), ("toggle sink", "goto sink")) in seqs
    for pos, new in seqs:
        d = [i for i in range(len(pos)) if pos[i] != new[i]]
        assert len(d) == 2 and d[1] == d[0] + 1 and pos[d[0]] == new[d[1]]
        assert (pos[d[0]], pos[d[1]]) != ("toggle sink", "pick milk")
    # logic: the goto before the pick removed, later actions shifted, the last repeated
    assert (
        ("toggle sink", "pick milk", "goto table", "place table"),
        ("toggle sink", "pick milk", "place table", "place table"),
    ) in logic
    # action: one non-goto argument changed within its class, verb kept
    for pos, new in action:
        d = [i for i in range(len(pos)) if pos[i] != new[i]]
        assert len(d) == 1
        assert pos[d[0]].split()[0] == new[d[0]].split()[0]
        if len(pos) > 1:
            assert not pos[d[0]].startswith("goto")
    last = ("toggle sink", "pick milk", "goto table", "place table")
    placed = {n[3] for p, n in action if p == last and n[3] != p[3]}
    assert placed and placed <= {"place fridge", "place drawer", "place sink", "place stove"}
    # place, switch on at the stove: timing; put-in-fridge has no timing candidate
    stove = np.array(
        [
            [
                A(skills.GOTO, FIX["stove"]),
                A(skills.PLACE, FIX["stove"]),
                A(skills.TOGGLE, FIX["stove"]),
                A(skills.TOGGLE, FIX["stove"]),
            ]
        ],
        np.int32,
    )
    c = np.asarray(cands(stove, np.ones_like(stove, bool)))
    np.testing.assert_array_equal(c[0, neg.TIMING_ERROR], [False, True, False, False])
    e, ev = windows_of(EGG_FRIDGE, 6)
    assert not np.asarray(cands(e, ev))[:, neg.TIMING_ERROR].any()
    # nothing real in the window: unchanged, NO_ERROR
    pad = np.full((1, 4), UNKNOWN, np.int32)
    o, k = gen(jax.random.PRNGKey(0), pad, np.zeros((1, 4), bool), 3)
    assert (np.asarray(k) == neg.NO_ERROR).all()
    np.testing.assert_array_equal(np.asarray(o)[0], np.repeat(pad, 3, 0))


# ------------------------------------------------------------------ subgoal level --
@pytest.fixture(scope="module")
def sampled_tasks():
    cfg = envs.make_config("household", max_horizon=4, min_horizon=2)
    obj_type = jnp.array([0, 1, 2, 3, -1, -1])
    rec = jnp.array([scene.FRIDGE, scene.DRAWER, scene.TABLE, scene.SINK, -1, -1])
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    return jax.vmap(lambda k: sample_task(k, cfg, obj_type, rec))(keys)


def _topological(order, valid, deps):
    """No subgoal comes before one it needs (order: [S] source index, -1 dropped)."""
    kept = [int(i) for i, ok in zip(order, valid, strict=True) if ok]
    n = len(kept)
    return all(not deps[kept[p], kept[q]] for p in range(n) for q in range(p + 1, n))


def test_subgoal_negatives_against_deps(sampled_tasks):
    t = sampled_tasks
    valid = np.asarray(t.kind >= 0)
    deps = np.asarray(t.deps)
    ids = jnp.broadcast_to(jnp.arange(valid.shape[1]), valid.shape)
    out, out_valid, kind = sub_gen(jax.random.PRNGKey(0), ids, t.deps, t.kind >= 0, 8, -1)
    assert out.shape == (64, 8, 4) and out_valid.shape == (64, 8, 4) and kind.shape == (64, 8)
    out, out_valid, kind = map(np.asarray, (out, out_valid, kind))
    assert set(kind.ravel().tolist()) == {0, 1, 2, 3}
    for b in range(64):
        for n in range(8):
            o, ov, k = out[b, n], out_valid[b, n], kind[b, n]
            assert _topological(np.arange(4), valid[b], deps[b])
            if k == neg.TIMING_ERROR:
                assert sorted(o[ov]) == sorted(np.nonzero(valid[b])[0])
                assert (o != np.arange(4)).any()
                assert _topological(o, ov, deps[b])
            elif k == neg.SEQUENCE_ERROR:
                assert sorted(o[ov]) == sorted(np.nonzero(valid[b])[0])
                assert not _topological(o, ov, deps[b])
            elif k == neg.LOGIC_ERROR:
                assert ov.sum() == valid[b].sum() - 1
                (dropped,) = set(np.nonzero(valid[b])[0]) - set(o[ov].tolist())
                assert any(deps[b, j, dropped] for j in o[ov])  # a kept subgoal needed it
            else:
                assert (ov == valid[b]).all() and (o != np.arange(4)).sum() == 1
    # timing exists exactly where two adjacent subgoals are independent (pick_two)
    fam = np.asarray(t.family)
    has_two = [(fam[b][valid[b]] == tasks.PICK_TWO).any() for b in range(64)]
    has_timing = (kind == neg.TIMING_ERROR).any(-1)
    assert not has_timing[~np.asarray(has_two)].any() and has_timing.any()


def test_subgoal_negatives_token_rows(sampled_tasks):
    t = sampled_tasks
    out, out_valid, kind = sub_gen(
        jax.random.PRNGKey(1), t.subgoal_tokens, t.deps, t.kind >= 0, 4, 0
    )
    assert out.shape == (64, 4, *t.subgoal_tokens.shape[1:]) and out.dtype == t.subgoal_tokens.dtype
    out, kind, tok = np.asarray(out), np.asarray(kind), np.asarray(t.subgoal_tokens)
    obj, rec = set(tasks.OBJ_TOKEN.tolist()), set(tasks.REC_TOKEN.tolist())
    n_action = 0
    for b, n in zip(*np.nonzero(kind == neg.ACTION_ERROR), strict=True):
        d = np.argwhere(out[b, n] != tok[b])
        assert len(d) == 1  # one word of one subgoal
        old, new = tok[b][tuple(d[0])], out[b, n][tuple(d[0])]
        assert (old in obj and new in obj) or (old in rec and new in rec)
        n_action += 1
    assert n_action > 0
    assert not (out[kind >= 0] == tok[np.nonzero(kind >= 0)[0]]).all(axis=(-1, -2)).any()


# ------------------------------------------------------------------- env replays --
EPISODES = 16  # one batch size for every replay call: one compilation
WINDOW = 4


def scripted_policy(env, script):
    """Plays ``script[t]`` at step t; a negative entry lets the oracle choose."""

    def init(key, state):
        del key, state
        return jnp.int32(0)

    def act(c, state, key):
        del key
        o, _, _ = oracle_lib.oracle(env.layout, state.pipeline_state)
        s = script[jnp.minimum(c, script.shape[0] - 1)]
        return jnp.where(s >= 0, s, o), c + 1, {}

    return init, act


@pytest.fixture(scope="module")
def replays():
    env = envs.make("household", max_horizon=2, families=("clean", "heat", "pick_place", "cool"))
    t_max = env.max_steps

    def one(key, script):
        logs = rollout.make_runner(env, scripted_policy(env, script), t_max)(key[None])
        return jax.tree.map(lambda x: x[0], logs)

    replay = jax.jit(jax.vmap(one))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(jnp.arange(EPISODES))
    expert = replay(keys, -jnp.ones((EPISODES, t_max), jnp.int32))
    acts, valid = np.asarray(expert.executed), np.asarray(expert.valid)
    assert np.asarray(expert.success).all(), "the oracle solves every episode"
    lengths = valid.sum(-1)
    # every negative of every window of every episode (one generator call), as full scripts
    steps = np.arange(t_max)[:, None] + np.arange(-WINDOW + 1, 1)[None, :]  # [T, W]
    wv = (steps >= 0)[None] & (steps < lengths[:, None, None])  # [E, T, W]
    wa = np.where(wv, acts[:, np.clip(steps, 0, None)], UNKNOWN)
    out, kind = map(np.asarray, gen(jax.random.PRNGKey(11), wa, wv, 4))
    cases = {k: [] for k in range(4)}
    for e in range(EPISODES):
        ep = np.where(np.arange(t_max) < lengths[e], acts[e], skills.DONE)
        for t in range(lengths[e]):
            ok = wv[e, t]
            for n in range(4):
                full = ep.copy()
                full[steps[t][ok]] = out[e, t, n][ok]
                first = int(np.nonzero(full != ep)[0][0])
                cases[int(kind[e, t, n])].append((e, t, first, full))
    rng = np.random.default_rng(0)
    per_kind = EPISODES // 4
    chosen = []
    for k in range(4):
        assert cases[k], f"no {neg.KINDS[k]} in the expert windows"
        # group by the (new) verb at the first changed step and draw from the groups in turn
        groups = {}
        for c in cases[k]:
            groups.setdefault(int(c[3][c[2]]) // skills.NUM_ARGS, []).append(c)
        if k == neg.TIMING_ERROR:  # both patterns: switch-on before place, pick before switch-off
            assert sorted(groups) == [skills.PICK, skills.TOGGLE], sorted(groups)
        shuffled = [[g[i] for i in rng.permutation(len(g))] for _, g in sorted(groups.items())]
        order = [g[i] for i in range(max(map(len, shuffled))) for g in shuffled if i < len(g)]
        chosen += [(k, *c) for c in order[:per_kind]]
    chosen += [chosen[-1]] * (EPISODES - len(chosen))
    logs = replay(
        keys[np.array([c[1] for c in chosen])],
        jnp.asarray(np.stack([c[4] for c in chosen]), jnp.int32),
    )
    return dict(
        expert=jax.tree.map(np.asarray, expert), chosen=chosen, logs=jax.tree.map(np.asarray, logs)
    )


def _cases(replays, kind):
    out = [(j, c) for j, c in enumerate(replays["chosen"]) if c[0] == kind]
    assert out
    return out


def test_replay_sequence_error_breaks_a_precondition(replays):
    ok = replays["logs"].action_ok
    for j, (_, e, _, i, _) in _cases(replays, neg.SEQUENCE_ERROR):
        assert replays["expert"].action_ok[e, i : i + 2].all()
        assert not ok[j, i : i + 2].all(), "one of the reversed actions fails"


def test_replay_logic_error_breaks_a_precondition(replays):
    ok = replays["logs"].action_ok
    for j, (_, e, t, i, _) in _cases(replays, neg.LOGIC_ERROR):
        assert replays["expert"].action_ok[e, i : t + 1].all()
        assert not ok[j, i : t + 1].all(), "an action that needed the removed one fails"


def test_replay_action_error_is_labelled(replays):
    for j, (_, e, _, i, _) in _cases(replays, neg.ACTION_ERROR):
        assert not replays["expert"].error_action[e, i]
        assert replays["logs"].error_action[j, i]


def test_replay_timing_error_still_completes(replays):
    for j, (_, e, _, _, _) in _cases(replays, neg.TIMING_ERROR):
        assert replays["logs"].success[j], "independent actions swapped: the task completes"
        assert replays["logs"].length[j] == replays["expert"].length[e]
