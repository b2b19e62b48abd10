"""Every skill's failure modes are reachable, physical where they should be, and labelled.

Scripted action sequences from reset states picked out of the shared pool (so no
extra compilation: one jitted single-environment ``step``). Each scenario also
runs its *contrast* where that is cheap (the same skill succeeding once its
precondition holds), so a test cannot pass by an action that never works.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from recapa_jax.envs import scene, skills, tasks, taxonomy, world

FRIDGE, DRAWER, SINK, STOVE, TABLE, LAMP = range(6)
OPEN_RECEPTACLES = (SINK, STOVE, TABLE)
# A skill whose precondition fails does not move the gripper: it only settles.
# Its position servo sags m g / kp = 5.4 mm under gravity, and a failed skill's
# set-point is the *measured* position, so each failed action lets it sink by
# about that much (see the report: the set-point should be kept instead). A skill
# that runs moves the gripper by 5 cm or more. Tolerance per failed action:
STAYED = 0.01


def obj(verb, obj_type):
    return skills.encode(verb, int(obj_type))


def fix(verb, fixture):
    return skills.encode(verb, tasks.NUM_OBJECT_TYPES + fixture)


class Script:
    """Steps one environment through actions, keeping every state."""

    def __init__(self, env, step1, state):
        self.env, self.step1 = env, step1
        self.states = [state]

    def do(self, *actions):
        for a in actions:
            self.states.append(self.step1(self.states[-1], a))
        return self.info

    @property
    def state(self):
        return self.states[-1]

    @property
    def ws(self):
        return self.state.pipeline_state

    @property
    def info(self):
        return {k: np.asarray(v) for k, v in self.state.info.items()}

    # physical read-outs of the latest state
    def gripper(self, i=-1):
        return np.asarray(world.gripper_pos(self.env.layout, self.states[i].pipeline_state.data))

    def obj_pos(self, slot, i=-1):
        return np.asarray(world.object_pos(self.env.layout, self.states[i].pipeline_state.data))[
            slot
        ]

    def location(self, slot):
        ws = self.ws
        return int(world.location(self.env.layout, ws.data, ws.holding)[slot])

    def fixture_q(self, i=-1):
        return np.asarray(world.fixture_joint(self.env.layout, self.states[i].pipeline_state.data))

    @property
    def holding(self):
        return int(self.ws.holding)

    def tag(self):
        ws = self.ws
        return int(taxonomy.primary_tag(ws.success, ws.flags, ws.flag_step))


@pytest.fixture(scope="module")
def scene_info(pool):
    """Per pool episode: initial object locations [P, N] and positions [P, N, 3]."""
    lay = pool.env.layout
    ws = pool.states.pipeline_state

    @jax.jit
    def f(ws):
        loc = jax.vmap(lambda w: world.location(lay, w.data, w.holding))(ws)
        pos = jax.vmap(lambda w: world.object_pos(lay, w.data))(ws)
        return loc, pos

    loc, pos = f(ws)
    return np.asarray(loc), np.asarray(pos)


@pytest.fixture
def script(pool, step1):
    def make(i):
        return Script(pool.env, step1, pool.take(int(i)))

    return make


def _failed(info):
    """The step's labels say: the action was wrong and did not do what it names."""
    assert info["error_action"] and not info["action_ok"] and not info["invalid"], info


def _pick_two_open(pool, scene_info):
    """An episode, and two present objects resting in open receptacles."""
    loc, _ = scene_info
    ot = pool.states.pipeline_state.obj_type
    for i in range(len(loc)):
        slots = [n for n in range(ot.shape[1]) if ot[i, n] >= 0 and loc[i, n] in OPEN_RECEPTACLES]
        if len(slots) >= 2:
            return i, slots[0], slots[1]
    raise AssertionError("no pool episode with two objects in open receptacles")


# ----------------------------------------------------------------- pick --
def test_pick_far_away(pool, scene_info, script):
    loc, pos = scene_info
    ot = pool.states.pipeline_state.obj_type
    far = (np.linalg.norm(pos[..., :2], axis=-1) > world.REACH + 0.05) & (ot >= 0)
    i, x = map(int, np.argwhere(far)[0])
    s = script(i)
    info = s.do(obj(skills.PICK, ot[i, x]))
    _failed(info)
    assert s.holding == -1
    assert np.abs(s.gripper() - s.gripper(0)).max() < STAYED  # the skill did not start
    assert np.abs(s.obj_pos(x) - s.obj_pos(x, 0)).max() < STAYED  # settles 3 mm


def test_pick_with_hands_full(pool, scene_info, script):
    i, x, y = _pick_two_open(pool, scene_info)
    ot = pool.states.pipeline_state.obj_type[i]
    s = script(i)
    s.do(obj(skills.GOTO, ot[x]))
    assert s.do(obj(skills.PICK, ot[x]))["action_ok"] and s.holding == x  # contrast
    assert s.do(obj(skills.GOTO, ot[y]))["action_ok"]
    y_before = s.obj_pos(y)
    _failed(s.do(obj(skills.PICK, ot[y])))
    assert s.holding == x
    assert np.abs(s.obj_pos(y) - y_before).max() < 1e-3


def test_pick_from_closed_fridge_is_blocked_by_the_lid(pool, scene_info, script):
    loc, _ = scene_info
    i, x = map(int, np.argwhere(loc == FRIDGE)[0])
    ot = pool.states.pipeline_state.obj_type[i]
    s = script(i)
    s.do(obj(skills.GOTO, ot[x]))
    x_before = s.obj_pos(x)
    info = s.do(obj(skills.PICK, ot[x]))
    _failed(info)
    assert s.holding == -1
    # physically blocked: the gripper rests on the lid (pressing it down a little,
    # within the hinge's range), far above the height it grasps at
    grasp_z = x_before[2] + scene.GRIPPER_RADIUS + scene.OBJECT_RADIUS + 0.005
    assert s.gripper()[2] > scene.LID_Z, s.gripper()
    assert s.gripper()[2] - grasp_z > 0.1, (s.gripper(), x_before)
    assert np.abs(s.obj_pos(x) - x_before).max() < 1e-2
    # contrast: open the lid, and the same pick works
    s.do(fix(skills.GOTO, FRIDGE))
    assert s.do(fix(skills.OPEN, FRIDGE))["action_ok"]
    s.do(obj(skills.GOTO, ot[x]))
    assert s.do(obj(skills.PICK, ot[x]))["action_ok"] and s.holding == x


# ---------------------------------------------------------------- place --
def test_place_without_holding(pool, script):
    s = script(0)
    s.do(fix(skills.GOTO, TABLE))
    q0 = np.asarray(s.ws.data.qpos)
    _failed(s.do(fix(skills.PLACE, TABLE)))
    assert s.holding == -1
    assert np.abs(np.asarray(s.ws.data.qpos) - q0).max() < 1e-2  # nothing moved


def _carry_to_drawer(pool, scene_info, script):
    i, x, _ = _pick_two_open(pool, scene_info)
    ot = pool.states.pipeline_state.obj_type[i]
    s = script(i)
    s.do(obj(skills.GOTO, ot[x]), obj(skills.PICK, ot[x]), fix(skills.GOTO, DRAWER))
    assert s.holding == x
    return s, x


def test_place_into_closed_drawer_lands_on_the_cover(pool, scene_info, script):
    s, x = _carry_to_drawer(pool, scene_info, script)
    _failed(s.do(fix(skills.PLACE, DRAWER)))
    assert s.holding == -1  # it let go ...
    on_cover = scene.COVER_Z + scene.SLAB_HALF_THICKNESS + scene.OBJECT_RADIUS
    assert abs(s.obj_pos(x)[2] - on_cover) < 0.02, s.obj_pos(x)  # ... onto the cover
    assert s.location(x) != DRAWER


def test_place_into_open_drawer_contrast(pool, scene_info, script):
    s, x = _carry_to_drawer(pool, scene_info, script)
    assert s.do(fix(skills.OPEN, DRAWER))["action_ok"]
    assert s.do(fix(skills.PLACE, DRAWER))["action_ok"]
    assert s.holding == -1 and s.location(x) == DRAWER


# ------------------------------------------------------ open / toggle --
@pytest.mark.parametrize(
    "verb,fixture",
    [(skills.OPEN, f) for f in (SINK, STOVE, TABLE, LAMP)]
    + [(skills.CLOSE, f) for f in (TABLE, LAMP)]
    + [(skills.TOGGLE, f) for f in (FRIDGE, DRAWER, TABLE)],
)
def test_fixture_action_on_the_wrong_kind_of_fixture(script, verb, fixture):
    s = script(1)
    assert s.do(fix(skills.GOTO, fixture))["action_ok"]
    q0 = s.fixture_q()
    _failed(s.do(fix(verb, fixture)))
    assert np.abs(s.fixture_q() - q0).max() < 0.05  # no joint moved


def test_fixture_actions_need_to_be_near(script):
    s = script(2)
    g0 = s.gripper()
    far = (fix(skills.OPEN, FRIDGE), fix(skills.TOGGLE, LAMP), fix(skills.PLACE, TABLE))
    for a in far:
        _failed(s.do(a))
    assert np.abs(s.gripper() - g0).max() < STAYED * len(far)
    # contrast: near the lamp, toggling switches it on
    s.do(fix(skills.GOTO, LAMP))
    assert s.do(fix(skills.TOGGLE, LAMP))["action_ok"]
    assert world.is_on(s.env.layout, s.ws.data)[LAMP]


# ----------------------------------------------------------------- done --
def test_done_early_is_premature(script):
    s = script(3)
    info = s.do(skills.DONE)
    assert info["error_action"] and info["error_subgoal"]
    assert bool(s.ws.ended) and not bool(s.ws.success)
    assert float(s.state.done) == 1.0
    assert s.tag() == taxonomy.PREMATURE_TERMINATION


# ------------------------------------------------------------- taxonomy --
def _tagged_episodes(pool, scene_info, script):
    """One scripted failing episode per taxonomy tag but timeout (its own test below)
    -> {tag: Script}."""
    ws = pool.states.pipeline_state
    task = ws.task
    ot = ws.obj_type
    out = {}

    # ordering: work on PUT(x, r) before its prerequisite CLEAN/HEAT/COOL(x)
    dep = np.isin(task.kind[:, 0], (tasks.CLEAN, tasks.HEAT, tasks.COOL)) & (
        task.kind[:, 1] == tasks.PUT
    )
    i = int(np.nonzero(dep)[0][0])
    s = script(i)
    info = s.do(fix(skills.GOTO, int(task.rec[i, 1])))
    assert info["error_subgoal"] and info["error_action"]
    s.do(skills.DONE)
    out[taxonomy.SUBGOAL_ORDERING] = s

    # grounding: name an object type that is not in the scene
    i = 4
    absent = sorted(set(range(tasks.NUM_OBJECT_TYPES)) - set(ot[i].tolist()))[0]
    s = script(i)
    _failed(s.do(obj(skills.GOTO, absent)))
    s.do(skills.DONE)
    out[taxonomy.ENTITY_GROUNDING] = s

    # premature termination
    s = script(5)
    s.do(skills.DONE)
    out[taxonomy.PREMATURE_TERMINATION] = s

    # looping: the same useless action three times (on a fixture no subgoal is about)
    one_put = (pool.horizon == 1) & (task.kind[:, 0] == tasks.PUT) & (task.rec[:, 0] != TABLE)
    i = int(np.nonzero(one_put)[0][0])
    s = script(i)
    s.do(*[fix(skills.TOGGLE, TABLE)] * taxonomy.LOOP_REPEATS, skills.DONE)
    out[taxonomy.LOOPING] = s
    return out


def test_every_taxonomy_tag_is_produced(pool, scene_info, script):
    eps = _tagged_episodes(pool, scene_info, script)
    assert sorted(eps) == list(range(taxonomy.TIMEOUT))  # timeout: the last tag
    for tag, s in eps.items():
        assert bool(s.ws.ended) and not bool(s.ws.success)
        assert s.tag() == tag, (
            taxonomy.TAGS[tag],
            np.asarray(s.ws.flags),
            np.asarray(s.ws.flag_step),
        )
        assert int(s.ws.flag_step[tag]) == 0 or tag == taxonomy.LOOPING


def test_grounding_off_task_object(pool, scene_info, script):
    """Picking up an object that no subgoal is about is flagged as a grounding error."""
    loc, _ = scene_info
    ws = pool.states.pipeline_state
    for i in range(len(loc)):
        about = set(ws.task.obj[i][ws.task.kind[i] >= 0].tolist())
        free = [
            n
            for n in range(ws.obj_type.shape[1])
            if ws.obj_type[i, n] >= 0 and n not in about and loc[i, n] in OPEN_RECEPTACLES
        ]
        if free:
            break
    y = free[0]
    s = script(i)
    info = s.do(obj(skills.GOTO, ws.obj_type[i, y]))
    assert info["error_action"] and info["action_ok"]  # it went there, but it was wrong
    assert bool(s.ws.flags[taxonomy.ENTITY_GROUNDING])


def test_time_limit_is_timeout(pool, script):
    """Useless, non-repeating actions until the time limit: tagged timeout, not looping."""
    task = pool.states.pipeline_state.task
    one_put = (pool.horizon == 1) & (task.kind[:, 0] == tasks.PUT) & (task.rec[:, 0] != TABLE)
    i = int(np.nonzero(one_put)[0][1])
    s = script(i)
    limit = s.env.config.extra_steps + s.env.config.steps_per_subgoal * 1
    useless = [fix(skills.TOGGLE, TABLE), fix(skills.CLOSE, TABLE)]
    for t in range(limit):
        assert not bool(s.ws.ended)
        s.do(useless[t % 2])
    assert bool(s.ws.ended) and not bool(s.ws.success)
    flags = np.asarray(s.ws.flags)
    assert flags[taxonomy.TIMEOUT] and flags.sum() == 1, flags
    assert int(s.ws.flag_step[taxonomy.TIMEOUT]) == limit - 1
    assert s.tag() == taxonomy.TIMEOUT
    # a finished episode is frozen
    t_end = int(s.ws.t)
    s.do(fix(skills.GOTO, TABLE))
    assert int(s.ws.t) == t_end and float(s.state.reward) == 0.0


def test_object_view_counts_each_type_where_it_is(pool):
    """``object_view``: the same observation plus, per object type, its count present,
    in each receptacle, held and shut in a closed fridge or drawer, checked against the
    per-slot state by counting."""
    from recapa_jax import envs

    env = envs.make("household", min_horizon=1, max_horizon=12, num_objects=6, object_view=True)
    idx = np.arange(16)
    ws = pool.take(idx).pipeline_state
    obs = np.asarray(jax.jit(jax.vmap(env.observation))(ws))
    base = np.asarray(pool.states.obs)[idx]
    n_types = tasks.NUM_OBJECT_TYPES
    assert obs.shape == (16, base.shape[1] + n_types * 9)
    np.testing.assert_array_equal(obs[:, : base.shape[1]], base)
    view = obs[:, base.shape[1] :].reshape(16, n_types, 9)
    loc = np.asarray(jax.vmap(world.location, (None, 0, 0))(env.layout, ws.data, ws.holding))
    is_open = np.asarray(jax.vmap(world.is_open, (None, 0))(env.layout, ws.data))
    types, holding = np.asarray(ws.obj_type), np.asarray(ws.holding)
    openable = (scene.FRIDGE, scene.DRAWER)
    for i in range(16):
        want = np.zeros((n_types, 9))
        for slot, t in enumerate(types[i]):
            if t < 0:
                continue
            want[t, 0] += 1
            if loc[i, slot] >= 0:
                want[t, 1 + loc[i, slot]] += 1
            want[t, 7] += slot == holding[i]
            where = loc[i, slot]
            want[t, 8] += where in openable and not is_open[i, where]
        np.testing.assert_array_equal(view[i], want)
    assert view[..., 1:7].sum() > 0  # some objects rest in a receptacle
    assert view[..., 8].sum() > 0  # and some are shut in one
