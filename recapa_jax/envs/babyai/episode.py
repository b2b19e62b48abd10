"""One BabyAI episode with the planner's markers, the oracle's step labels and the
failure taxonomy. The demonstration generator and the vectorised environment both
run episodes through :class:`EpisodeRunner`, so their labels agree by construction.

Time: ``t`` counts executed steps (0 after reset). The action taken at time t is
step t; its labels describe that action; its effects show in the view at t + 1.

Subgoals. The *true* current subgoal is the first (plan order) clause whose
verifier predicate has not fired yet. A clause's completion fires at the view time
``c_k`` (the step after the completing action). The *planner's* current subgoal
reads the completion *markers* instead: with ``marker_drop_prob`` a completion is
never reported, with ``marker_delay_prob`` it is reported ``marker_delay_steps``
later (at ``c_k + d``), otherwise at ``c_k``; one uniform draw per completion from
``numpy.random.default_rng([marker_seed, episode_seed])``, in completion order
(ties in index order), so a degraded run is reproducible and independent of how
episodes are spread over workers. ``planner_subgoal`` at time tau is the first
clause (plan order, which respects the dependencies) not reported by tau, capped at
``num_subgoals - 1``. Without degradation it equals the true current subgoal.

Step labels (the oracle: :mod:`recapa_jax.envs.babyai.oracle`), for action a:

- ``error_action``: a is not acceptable to the bot in the state it was taken in.
- ``error_subgoal`` (only for non-acceptable actions, as in the MJX suite):
  *out of order*: a works on a pending clause whose dependencies are incomplete
  (picks up / drops the object of a pickup or putnext clause, opens the door of an
  open clause, or arrives facing an object of a goto clause); *undo / abandon*:
  a drops the object of the workable putnext clause without completing it, picks up
  again the object a completed putnext clause placed, closes the door of a completed
  open clause, or destroys (opens) a box a remaining clause is about;
  *premature*: ``done`` before success when ``done_ends_episode``.
- ``action_ok``: a changed something (position, direction, carried object, or the
  cell in front); ``done`` never does.

Failure taxonomy (the tags of ``recapa_jax.envs.taxonomy``, same names and ids): a
flag is raised at the first step showing the pattern, and a failed episode's
primary tag is the earliest flag (ties in tag order), ``NONE`` (-1) when no flag
was raised ("untagged") or the episode succeeded:

- ``subgoal_ordering``: an out-of-order step (above);
- ``entity_grounding``: a non-acceptable pickup of an object no remaining clause is
  about, or a non-acceptable toggle that opens (destroys) a box;
- ``premature_termination``: ``done`` while clauses remain (``done_ends_episode``);
- ``looping``: the step brings the agent into a configuration for the third time
  (``LOOP_REPEATS``) since the last clause completed. The configuration: the agent's
  cell and direction, the carried object, every door's open / locked state and what
  lies in every cell (the grid by object identity, so a moved or destroyed object makes
  a new one). Not the second time: the bot itself, which sees only its 7x7 view, turns
  to look and back or spins once in about half its episodes (a third visit: 3 of 120
  bot episodes of GoToSeq / BossLevel, nearly every random-agent one). Also the same
  no-effect action three times in a row: a stall never leaves its configuration, so
  it makes no visits;
- ``timeout``: the step limit reached without success.

``done`` (action 6) is a no-op in BabyAI (its verifier ignores it unless
``BABYAI_DONE_ACTIONS`` is set): by default it stays one, labelled as a
non-acceptable action. ``done_ends_episode=True`` makes it end the episode as a
failure (the MJX suite's semantics, and the only way to premature termination).
"""

from __future__ import annotations

from collections import Counter, namedtuple

import numpy as np

from recapa_jax.envs.babyai import levels, vocab
from recapa_jax.envs.babyai.obs import DONE, DROP, NUM_ACTIONS, PICKUP, TOGGLE, encode_obs, obs_size
from recapa_jax.envs.babyai.oracle import BotOracle
from recapa_jax.envs.babyai.planner import GOTO, OPEN, PUTNEXT, Plan, mission_text, plan_instrs
from recapa_jax.envs.babyai.planner import PICKUP as PICKUP_KIND

# The failure taxonomy of recapa_jax.envs.taxonomy (tested to be identical; not imported
# here because that module imports JAX, and this one runs in light worker processes).
SUBGOAL_ORDERING, ENTITY_GROUNDING, PREMATURE_TERMINATION, LOOPING, TIMEOUT = range(5)
TAGS = ("subgoal_ordering", "entity_grounding", "premature_termination", "looping", "timeout")
NUM_TAGS = len(TAGS)
NONE = -1
LOOP_REPEATS = 3
NEVER = np.iinfo(np.int64).max


def check_int(name: str, value, low: int, none_ok: bool = False):
    """``value`` if it is an int >= ``low`` (0 or 1; or None where ``none_ok``), else
    ``ValueError`` naming it."""
    if (value is None and none_ok) or (isinstance(value, (int, np.integer)) and value >= low):
        return value
    kind = "a positive int" if low == 1 else "an int >= 0"
    raise ValueError(f"{name} must be {kind}{' or None' if none_ok else ''}, got {value!r}")


def tag_name(tag: int) -> str:
    """Tag id -> name (``"untagged"`` for ``NONE``)."""
    return TAGS[int(tag)] if int(tag) >= 0 else "untagged"


def primary_tag(success: bool, flag_step: np.ndarray) -> int:
    """Earliest raised flag (ties in tag order), NONE for success or no flag.
    ``flag_step`` [NUM_TAGS] int, -1 = not raised."""
    if success or (flag_step < 0).all():
        return NONE
    when = np.where(flag_step >= 0, flag_step, NEVER)
    return int(np.argmin(when))


class MarkerConfig:
    """Completion-marker degradation (see the module docstring)."""

    def __init__(self, drop_prob=0.0, delay_prob=0.0, delay_steps=0, seed=0):
        drop_prob, delay_prob = float(drop_prob), float(delay_prob)
        if not (0.0 <= drop_prob <= 1.0 and 0.0 <= delay_prob <= 1.0):
            raise ValueError(
                f"marker_drop_prob={drop_prob} and marker_delay_prob={delay_prob} must be in [0, 1]"
            )
        if drop_prob + delay_prob > 1.0 + 1e-12:
            raise ValueError(
                f"marker_drop_prob + marker_delay_prob = {drop_prob + delay_prob} > 1 "
                f"(each completion is dropped, delayed or reported on time)"
            )
        check_int("marker_delay_steps", delay_steps, 0)
        if delay_prob > 0 and delay_steps == 0:
            raise ValueError("marker_delay_prob > 0 needs marker_delay_steps >= 1")
        self.drop_prob, self.delay_prob = drop_prob, delay_prob
        self.delay_steps, self.seed = int(delay_steps), int(seed)


class EpisodeRunner:
    """One environment running one episode at a time (no auto-reset).

    Args:
      level_id: a registered BabyAI level id.
      max_steps: step limit (``min`` with the level's own ``max_steps``); None: the level's.
      prompt_len, subgoal_len, max_subgoals: padded sizes Lp, Ls, S (errors if exceeded).
      markers: :class:`MarkerConfig`.
      ties: the oracle's navigation-tie analysis (needed for labels of non-bot agents;
        demonstrations driven by the bot skip it).
      done_ends_episode: see the module docstring.
    """

    def __init__(
        self,
        level_id: str,
        *,
        max_steps: int | None = None,
        prompt_len: int = vocab.MAX_PROMPT_LEN,
        subgoal_len: int = vocab.MAX_SUBGOAL_LEN,
        max_subgoals: int = vocab.MAX_SUBGOALS,
        markers: MarkerConfig | None = None,
        ties: bool = True,
        done_ends_episode: bool = False,
    ):
        self.max_steps = check_int("max_steps", max_steps, 1, none_ok=True)
        self.level_id = levels.check_level(level_id)
        self.env = levels.make_env(level_id)
        self.prompt_len, self.subgoal_len, self.max_subgoals = prompt_len, subgoal_len, max_subgoals
        self.markers = markers or MarkerConfig()
        self.ties, self.done_ends_episode = ties, done_ends_episode
        self.seed: int | None = None

    # ------------------------------------------------------------------ reset --
    def reset(self, seed: int, mission=None) -> None:
        """Start the episode of level seed ``seed``.

        ``mission``: optional callable ``env -> instruction tree`` replacing the level's
        mission after the reset (a hand-written mission in a real level's layout: the
        verifier is reset on it and ``env.mission`` set to its surface text).
        """
        env = self.env
        self.seed = int(seed)
        raw = levels.quiet_reset(env, seed)
        if mission is not None:
            instrs = mission(env)
            instrs.reset_verifier(env)
            env.instrs = instrs
            env.mission = env.surface = mission_text(instrs)
            raw = env.gen_obs()
        self.plan: Plan = plan_instrs(env.instrs)
        s = self.plan.num_subgoals
        if s > self.max_subgoals:
            raise ValueError(
                f"{self.level_id} seed {seed}: the mission {env.mission!r} has {s} clauses, "
                f"more than max_subgoals={self.max_subgoals}"
            )
        self.obs_dim = obs_size(env.agent_view_size)
        self.obs = encode_obs(raw, env)
        self.prompt_tokens = vocab.tokenize(env.mission, self.prompt_len)
        self.subgoal_tokens = vocab.tokenize_many(
            self.plan.texts, self.max_subgoals, self.subgoal_len
        )
        pad = self.max_subgoals - s
        self.family = np.pad(self.plan.kinds, (0, pad), constant_values=-1)  # [S] int32
        self.deps = np.pad(self.plan.deps, (0, pad))  # [S, S] bool
        self.level_max_steps = int(env.max_steps)
        self.limit = int(min(self.max_steps or self.level_max_steps, self.level_max_steps))
        self.t, self.ended, self.success = 0, False, False
        self.done = np.zeros(s, bool)
        self.completed_at = np.full(s, -1, np.int64)
        self.reported_at = np.full(s, NEVER, np.int64)
        self.flag_step = np.full(NUM_TAGS, -1, np.int64)
        self.failure_tag = NONE
        self._rng = np.random.default_rng([self.markers.seed, self.seed])
        self._last_action, self._noop_repeats = -1, 0
        self._doors = [c for c in env.grid.grid if c is not None and c.type == "door"]
        self._config = self._configuration()
        self._visits = Counter({self._config: 1})  # arrivals since the last completion
        self.oracle = BotOracle(env, self.plan, ties=self.ties)

    # --------------------------------------------------------------- queries --
    def true_subgoal(self) -> int:
        return min(self.plan.current(self.done), self.plan.num_subgoals - 1)

    def planner_subgoal(self) -> int:
        reported = self.reported_at <= self.t
        return min(self.plan.current(reported), self.plan.num_subgoals - 1)

    def static_view(self) -> dict:
        """The fields of :meth:`view` fixed for the episode (set at reset)."""
        return {
            "prompt_tokens": self.prompt_tokens,
            "subgoal_tokens": self.subgoal_tokens,
            "num_subgoals": np.int32(self.plan.num_subgoals),
            "family": self.family,
            "deps": self.deps,
            "seed": np.int64(self.seed),
        }

    def dynamic_view(self) -> dict:
        """The fields of :meth:`view` that change with the steps."""
        ended = self.ended
        return {
            "obs": self.obs,
            "t": np.int32(self.t),
            "planner_subgoal": np.int32(self.planner_subgoal()),
            "true_subgoal": np.int32(self.true_subgoal()),
            "done": np.bool_(ended),
            "success": np.bool_(self.success),
            "oracle_action": np.int32(-1 if ended else self.oracle.action),
            "acceptable": np.zeros(NUM_ACTIONS, bool) if ended else self.oracle.acceptable(),
            "subgoal_done": np.pad(self.done, (0, self.max_subgoals - self.done.size)),
            "state_changing": np.zeros(NUM_ACTIONS, bool) if ended else state_changing(self.env),
            "flags": self.flag_step >= 0,
            "failure_tag": np.int32(self.failure_tag),
        }

    def view(self) -> dict:
        """Per-episode arrays of the current state (see ``BabyAIVecEnv`` for the fields)."""
        return {**self.dynamic_view(), **self.static_view()}

    @staticmethod
    def empty_info() -> dict:
        """Labels of a step that did not happen (the episode had ended)."""
        return {
            "valid": np.bool_(False),
            "executed_action": np.int32(-1),
            "error_action": np.bool_(False),
            "error_subgoal": np.bool_(False),
            "action_ok": np.bool_(False),
            "oracle_action": np.int32(-1),
            "acceptable": np.zeros(NUM_ACTIONS, bool),
            "subgoal": np.int32(-1),
            "ended": np.bool_(False),
            "success": np.bool_(False),
            "failure_tag": np.int32(NONE),
        }

    # ------------------------------------------------------------------ step --
    def step(self, action) -> dict:
        """Execute ``action`` (int in [0, 7)); a no-op with ``valid=False`` once ended."""
        if self.ended:
            return self.empty_info()
        a = int(action)
        if not 0 <= a < NUM_ACTIONS:
            raise ValueError(f"action {action!r} out of range [0, {NUM_ACTIONS})")
        env = self.env
        acc = self.oracle.acceptable()
        acceptable = bool(acc[a])
        oracle_action = self.oracle.action
        subgoal = self.true_subgoal()
        done_before = self.done.copy()
        before = _before(env)
        raw, reward, terminated, truncated, _ = env.step(a)
        t_pre = self.t
        self.t += 1
        mission_success = bool(terminated and reward > 0)
        newly = self._complete(self.plan.done(mission_success))
        ev = _events(env, a, before)

        # ---- subgoal-level label and taxonomy -----------------------------------
        out_of_order = undo = grounding = False
        if not acceptable:
            out_of_order, undo = self._subgoal_errors(done_before, newly, ev)
            off_task = ev.picked is not None and not self._relevant(ev.picked, done_before)
            grounding = off_task or ev.box_opened is not None
        premature = a == DONE and self.done_ends_episode and not mission_success
        looping = self._looping(a, not ev.action_ok, newly)
        limit_hit = (self.t >= self.limit or truncated) and not mission_success
        # in tag order: SUBGOAL_ORDERING, ENTITY_GROUNDING, PREMATURE_TERMINATION, LOOPING, TIMEOUT
        for tag, raised in enumerate((out_of_order, grounding, premature, looping, limit_hit)):
            if raised and self.flag_step[tag] < 0:
                self.flag_step[tag] = t_pre

        self.success = mission_success
        self.ended = bool(terminated or truncated or premature or self.t >= self.limit)
        if self.ended:
            self.failure_tag = primary_tag(self.success, self.flag_step)
        else:
            self.oracle.advance(a, self.done)
        self.obs = encode_obs(raw, env)
        return {
            "valid": np.bool_(True),
            "executed_action": np.int32(a),
            "error_action": np.bool_(not acceptable),
            "error_subgoal": np.bool_(out_of_order or undo or premature),
            "action_ok": np.bool_(ev.action_ok),
            "oracle_action": np.int32(oracle_action),
            "acceptable": acc,
            "subgoal": np.int32(subgoal),
            "ended": np.bool_(self.ended),
            "success": np.bool_(self.success and self.ended),
            "failure_tag": np.int32(self.failure_tag if self.ended else NONE),
        }

    def _complete(self, now: np.ndarray) -> np.ndarray:
        """Latch the verifier's completions ``now`` [S] and draw when each new one is
        reported (module docstring). -> indices of the newly completed clauses."""
        now = now | self.done
        newly = np.flatnonzero(now & ~self.done)
        self.done = now
        self.completed_at[newly] = self.t
        m = self.markers
        for k in newly:
            u = self._rng.random()
            if u < m.drop_prob:
                self.reported_at[k] = NEVER
            elif u < m.drop_prob + m.delay_prob:
                self.reported_at[k] = self.t + m.delay_steps
            else:
                self.reported_at[k] = self.t
        return newly

    def _looping(self, a: int, noop: bool, newly: np.ndarray) -> bool:
        """Count the step's no-effect repeats and configuration visits (module docstring)."""
        repeated = noop and a == self._last_action and self._noop_repeats > 0
        self._noop_repeats = self._noop_repeats + 1 if repeated else int(noop)
        self._last_action = a
        if newly.size:  # progress: the visits before it are no loop
            self._visits.clear()
        config = self._configuration()
        arrived = config != self._config or newly.size > 0
        self._config = config
        self._visits[config] += arrived
        revisit = arrived and self._visits[config] >= LOOP_REPEATS
        return self._noop_repeats >= LOOP_REPEATS or revisit

    # ------------------------------------------------------------- helpers --
    def _configuration(self) -> int:
        """Hash of the configuration a loop returns to (module docstring); the grid's
        cells by identity: a dropped, picked-up or destroyed object changes them."""
        env = self.env
        doors = tuple((d.is_open, d.is_locked) for d in self._doors)
        cells = tuple(map(id, env.grid.grid))
        return hash((tuple(env.agent_pos), int(env.agent_dir), id(env.carrying), doors, cells))

    def _relevant(self, obj, done_before) -> bool:
        """Whether a remaining pickup / putnext clause is about ``obj`` (to be carried)."""
        return any(
            (sg.kind == PICKUP_KIND and _in(obj, sg.instr.desc))
            or (sg.kind == PUTNEXT and _in(obj, sg.instr.desc_move))
            for k, sg in enumerate(self.plan.subgoals)
            if not done_before[k]
        )

    def _subgoal_errors(self, done_before, newly, ev: _Events) -> tuple[bool, bool]:
        """(out of order, undo / abandon) of a non-acceptable step (module docstring)."""
        plan = self.plan
        picked, dropped, box = ev.picked, ev.dropped, ev.box_opened
        touched = {GOTO: ev.arrived, PICKUP_KIND: picked, OPEN: ev.opened}  # by clause kind
        workable = ~(plan.deps & ~done_before[None, :]).any(-1)
        out_of_order = undo = False
        for k, sg in enumerate(plan.subgoals):
            ins = sg.instr
            if done_before[k]:
                if sg.kind == OPEN and _in(ev.closed, ins.desc):
                    undo = True
                if sg.kind == PUTNEXT and _in(picked, ins.desc_move):
                    undo = True
                continue
            if sg.kind == PUTNEXT:
                about = _in(picked, ins.desc_move) or _in(dropped, ins.desc_move)
            else:
                about = _in(touched[sg.kind], ins.desc)
            if about and not workable[k]:
                out_of_order = True
            abandoned = sg.kind == PUTNEXT and workable[k] and k not in newly
            if abandoned and _in(dropped, ins.desc_move):
                undo = True
            descs = [
                getattr(ins, n) for n in ("desc", "desc_move", "desc_fixed") if hasattr(ins, n)
            ]
            if any(_in(box, d) for d in descs):
                undo = True
        return out_of_order, undo


def state_changing(env) -> np.ndarray:
    """[NUM_ACTIONS] bool: the pickup, drop and toggle actions that would change the
    grid now (pick up a pickable object in front with empty hands, drop into an empty
    cell in front, toggle a door one may open or close, or a box). The ``slip`` regime
    forces one of those the oracle does not accept."""
    front, carrying = env.grid.get(*env.front_pos), env.carrying
    door = front is not None and front.type == "door"
    unlockable = carrying is not None and carrying.type == "key" and door
    out = np.zeros(NUM_ACTIONS, bool)
    out[PICKUP] = front is not None and front.can_pickup() and carrying is None
    out[DROP] = front is None and carrying is not None
    out[TOGGLE] = (front is not None and front.type == "box") or (
        door and (not front.is_locked or (unlockable and carrying.color == front.color))
    )
    return out


# The agent's side of the state before a step (``front``: the cell in front).
_Before = namedtuple("_Before", "pos dir carrying front_pos front front_state")
# What a step did: ``action_ok`` (it changed something), and the objects it picked up,
# dropped, opened (a door), closed, destroyed (a box opened) or arrived facing (None
# where nothing of the kind happened).
_Events = namedtuple("_Events", "action_ok picked dropped opened closed box_opened arrived")


def _before(env) -> _Before:
    front_pos = tuple(env.front_pos)
    front = env.grid.get(*front_pos)
    pos, carrying = tuple(env.agent_pos), env.carrying
    return _Before(pos, int(env.agent_dir), carrying, front_pos, front, _cell_state(front))


def _events(env, a: int, b: _Before) -> _Events:
    carry1 = env.carrying
    front_pos1 = tuple(env.front_pos)
    front1 = env.grid.get(*front_pos1)
    moved = tuple(env.agent_pos) != b.pos or int(env.agent_dir) != b.dir
    front_changed = front_pos1 == b.front_pos and (
        front1 is not b.front or _cell_state(front1) != b.front_state
    )
    front, was_open = b.front, b.front_state[1]
    door = a == TOGGLE and front is not None and front.type == "door"
    box = a == TOGGLE and front is not None and front.type == "box" and front1 is not front
    new_front = front1 is not None and (front1 is not front or front_pos1 != b.front_pos)
    return _Events(
        action_ok=a != DONE and (moved or carry1 is not b.carrying or front_changed),
        picked=carry1 if (a == PICKUP and b.carrying is None and carry1 is not None) else None,
        dropped=b.carrying if (a == DROP and b.carrying is not None and carry1 is None) else None,
        opened=front if (door and front.is_open and not was_open) else None,
        closed=front if (door and not front.is_open and was_open) else None,
        box_opened=front if box else None,
        arrived=front1 if new_front else None,
    )


def _in(obj, desc) -> bool:
    """Whether ``obj`` (None: nothing, never in) is one of the objects ``desc`` names."""
    return any(obj is o for o in desc.obj_set)


def _cell_state(cell) -> tuple:
    if cell is None:
        return (None, False, False)
    return cell.type, bool(getattr(cell, "is_open", False)), bool(getattr(cell, "is_locked", False))
