"""The BabyAI bot as the oracle: its action, and the set of acceptable actions.

``minigrid.utils.baby_ai_bot.BabyAIBot`` keeps a stack of its own subgoals and
supports *advising mode*: ``replan(action_taken)`` is told the action the agent
actually took and re-plans from the resulting state (it plans to undo a wrong
pickup, drop or toggle, and re-routes after a wrong move). :class:`BotOracle` runs
one bot per episode that way, so its suggestion is always "what the bot would do
from where the agent really is".

When the bot cannot continue (an assertion inside its subgoals after an unusual
agent action, ``DisappearedBoxError`` after the agent opened a box, a suggested
``done`` while the mission is not complete, or a re-plan running past
``REPLAN_TIMEOUT_S``), a fresh bot is built on the same state: its stack holds only
the remaining clauses (in plan order) and it inherits the old bot's map of seen
cells (at most ``MAX_REBUILDS`` times per episode). If that fails too the oracle is
*unavailable* for the rest of the episode: ``action`` is -1 and every action counts
as acceptable (no judgement is possible). The re-plan deadline is armed only in this
package's worker processes (it uses SIGALRM).

Acceptable actions (ties)
-------------------------
The bot's action is always acceptable. Navigation admits true ties (a target
straight behind can be turned to by left or by right; a target diagonally ahead
can be reached by moving or turning first), so when the bot's action is a
navigation action (left, right, forward) issued by its ``GoNextToSubgoal`` towards
a fixed target cell, every navigation action that keeps the remaining cost of that
subgoal minimal is acceptable too. The cost is exact: a breadth-first search over
(cell, direction) states with unit-cost left / right / forward moves, through the
cells the bot's own search may use (seen by the agent, and empty or an open door),
to any state facing the target (for the bot's "PutNext" approach: facing an empty
cell next to the target). An action is acceptable iff it starts a shortest such
path. Nothing else is acceptable: a different interaction (pickup / drop / toggle),
``done``, or a move when the bot is not navigating (it is about to act, or it is
clearing a blocker), since those change the world or waste a step. When the bot's
navigation target cannot be reached without moving a blocker, only the bot's action
is acceptable.
"""

from __future__ import annotations

import collections
import contextlib
import signal
import threading
import types

import numpy as np
from minigrid.core.world_object import WorldObj
from minigrid.envs.babyai.core.verifier import ObjDesc
from minigrid.utils.baby_ai_bot import BabyAIBot, GoNextToSubgoal

from recapa_jax.envs.babyai.obs import DONE, FORWARD, LEFT, NUM_ACTIONS, RIGHT
from recapa_jax.envs.babyai.planner import Plan

REPLAN_TIMEOUT_S = 10.0
# The re-plan deadline uses SIGALRM, so it is armed only in this package's worker
# processes (``_worker.serve`` turns it on), never in a caller's process.
DEADLINE_ENABLED = False
MAX_REBUILDS = 8  # per episode; then the oracle gives up
_DIR_TO_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))


class _Timeout(Exception):
    pass


@contextlib.contextmanager
def _deadline(seconds: float):
    """Raise ``_Timeout`` inside the block after ``seconds`` (in worker processes, main
    thread only; elsewhere a no-op)."""
    if not DEADLINE_ENABLED or threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Timeout(f"bot re-plan took more than {seconds} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _fast_breadth_first_search(self, initial_states, accept_fn, ignore_blockers):
    """``BabyAIBot._breadth_first_search`` with a deque instead of ``queue = queue[1:]``
    (quadratic): the same states in the same order, the same results and counters
    (tested against the original on whole episodes). Bound to a bot instance."""
    self.bfs_counter += 1
    queue = collections.deque((state, None) for state in initial_states)
    grid = self.mission.unwrapped.grid
    cells, width, height = grid.grid, grid.width, grid.height
    vis_mask = self.vis_mask
    previous_pos = dict()
    while queue:
        state, prev_pos = queue.popleft()
        i, j, di, dj = state
        if (i, j) in previous_pos:
            continue
        self.bfs_step_counter += 1
        cell = cells[j * width + i] if (0 <= i < width and 0 <= j < height) else grid.get(i, j)
        previous_pos[(i, j)] = prev_pos
        if accept_fn((i, j), cell):
            path = []
            pos = (i, j)
            while pos:
                path.append(pos)
                pos = previous_pos[pos]
            return path, (i, j), previous_pos
        if not vis_mask[i, j]:
            continue
        if cell:
            if cell.type == "wall":
                continue
            elif cell.type == "door":
                if not cell.is_open:
                    continue
            elif not ignore_blockers:
                continue
        for k, m in ((di, dj), (dj, di), (-dj, -di), (-di, -dj)):
            queue.append(((i + k, j + m, k, m), (i, j)))
    return None, None, previous_pos


def _recording_find_obj_pos(self, obj_desc, adjacent=False):
    """``BabyAIBot._find_obj_pos``, remembering its last answer for the tie analysis."""
    result = type(self)._find_obj_pos(self, obj_desc, adjacent)
    self._recapa_last_find = (obj_desc, bool(adjacent), self.bfs_counter, result)
    return result


def make_bot(env, fast: bool = True) -> BabyAIBot:
    """A ``BabyAIBot`` for a freshly reset level; ``fast`` binds the deque BFS."""
    bot = BabyAIBot(env)
    if fast:
        bot._breadth_first_search = types.MethodType(_fast_breadth_first_search, bot)
    bot._find_obj_pos = types.MethodType(_recording_find_obj_pos, bot)
    return bot


def _nav_target(bot: BabyAIBot, sg: GoNextToSubgoal, putnext: bool):
    """The cell the bot's ``GoNextToSubgoal`` heads for (None: no fixed target)."""
    if isinstance(sg.datum, ObjDesc):
        last = getattr(bot, "_recapa_last_find", None)
        if last is not None and last[0] is sg.datum and last[1] == putnext:
            return last[3][1]  # what the bot's subgoal just looked up, same state
        return type(bot)._find_obj_pos(bot, sg.datum, putnext)[1]
    if isinstance(sg.datum, WorldObj):
        return sg.datum.cur_pos
    return sg.datum


def navigation_ties(bot: BabyAIBot, env) -> set[int] | None:
    """Navigation actions starting a shortest path for the bot's current
    ``GoNextToSubgoal`` (see the module docstring), or ``None`` when the bot is not
    navigating towards a fixed target or the target is unreachable without blockers."""
    if not bot.stack or not isinstance(bot.stack[-1], GoNextToSubgoal):
        return None
    putnext = bot.stack[-1].reason == "PutNext"
    target = _nav_target(bot, bot.stack[-1], putnext)
    if target is None:
        return None
    tx, ty = int(target[0]), int(target[1])
    x, y = int(env.agent_pos[0]), int(env.agent_pos[1])
    if abs(tx - x) + abs(ty - y) == (1 if putnext else 0):
        return None  # the bot is stepping off the target cell: no tie analysis
    grid, width = env.grid, env.grid.width
    # cell index c = y * width + x; vis_mask is [x, y]
    seen = bot.vis_mask.T.reshape(-1).tolist()
    free = [
        v and (cell is None or (cell.type == "door" and cell.is_open))
        for v, cell in zip(seen, grid.grid, strict=True)
    ]
    goal_cells = {ty * width + tx}
    if putnext:  # facing an empty cell next to the target
        near = [(tx + dx, ty + dy) for dx, dy in _DIR_TO_VEC]
        goal_cells = {
            j * width + i
            for i, j in near
            if 0 <= i < width and 0 <= j < grid.height and grid.grid[j * width + i] is None
        }
    return _first_moves(free, goal_cells, width, 4 * (y * width + x) + int(env.agent_dir))


def _first_moves(free: list, goal_cells: set, width: int, start: int) -> set[int] | None:
    """Breadth-first search over states s = 4 * cell + direction with unit-cost left /
    right / forward (forward only into ``free`` cells) -> the first actions of the
    shortest paths from ``start`` to a state facing a cell of ``goal_cells`` (None: the
    start faces one already, or none is reachable)."""
    step = [1, width, -1, -width]  # _DIR_TO_VEC as cell-index offsets (walls bound the grid)

    def is_goal(s: int) -> bool:
        return (s >> 2) + step[s & 3] in goal_cells

    if is_goal(start):
        return None
    bit = {LEFT: 1, RIGHT: 2, FORWARD: 4}
    first = {start: 0}  # state -> bitmask of first actions of shortest paths to it
    frontier = [start]
    for _ in range(4 * len(free)):
        layer: dict[int, int] = {}
        for s0 in frontier:
            c, d = s0 >> 2, s0 & 3
            fc = c + step[d]
            succ = ((LEFT, 4 * c + (d - 1) % 4), (RIGHT, 4 * c + (d + 1) % 4))
            if 0 <= fc < len(free) and free[fc]:
                succ = succ + ((FORWARD, 4 * fc + d),)
            for a, s2 in succ:
                m = bit[a] if s0 == start else first[s0]
                if s2 in layer:
                    layer[s2] |= m
                elif s2 not in first:
                    layer[s2] = m
        if not layer:
            return None
        first.update(layer)
        found = 0
        for s2, m in layer.items():
            if is_goal(s2):
                found |= m
        if found:
            return {a for a, b in bit.items() if found & b}
        frontier = list(layer)
    return None


class BotOracle:
    """One episode's bot in advising mode (see the module docstring).

    Args:
      env: the unwrapped BabyAI level, just reset.
      plan: its :class:`~recapa_jax.envs.babyai.planner.Plan`.
      ties: compute navigation ties for :meth:`acceptable` (off: only the bot's action).
    After construction and after every :meth:`advance`, ``action`` holds the bot's
    suggestion for the current state (-1 when unavailable).
    """

    def __init__(self, env, plan: Plan, ties: bool = True):
        self.env, self.plan, self.ties = env, plan, ties
        self.available, self.rebuilds, self.action = True, 0, -1
        self.last_error: str | None = None
        self.bot: BabyAIBot | None = None
        self._acceptable: np.ndarray | None = None
        try:
            with _deadline(REPLAN_TIMEOUT_S):
                self.bot = make_bot(env)
                self.action = self._check(self.bot.replan(), np.zeros(plan.num_subgoals, bool))
        except Exception as e:  # noqa: BLE001 - any bot failure is handled the same way
            self._recover(e, np.zeros(plan.num_subgoals, bool))

    def _check(self, action, done) -> int:
        action = int(action)
        if action == DONE and not done.all():
            raise RuntimeError("the bot suggests done while clauses remain")
        if not 0 <= action < NUM_ACTIONS:
            raise RuntimeError(f"the bot suggests action {action}")
        return action

    def _recover(self, error: Exception, done: np.ndarray) -> None:
        self.last_error = f"{type(error).__name__}: {error}"
        self._acceptable = None
        if self.rebuilds < MAX_REBUILDS:
            self.rebuilds += 1
            try:
                with _deadline(REPLAN_TIMEOUT_S):
                    bot = make_bot(self.env)
                    if self.bot is not None:
                        bot.vis_mask = self.bot.vis_mask.copy()
                    bot.stack = []
                    for k in reversed(range(self.plan.num_subgoals)):
                        if not done[k]:
                            bot._process_instr(self.plan.subgoals[k].instr)
                    self.bot = bot
                    self.action = self._check(bot.replan(), done)
                return
            except Exception as e2:  # noqa: BLE001
                self.last_error += f"; rebuilt bot: {type(e2).__name__}: {e2}"
        self.available = False
        self.bot = None
        self.action = -1

    def advance(self, action_taken: int, done: np.ndarray) -> None:
        """Tell the bot the action the agent executed (after ``env.step``), re-plan.

        ``done`` [S] bool: the clauses complete after the step.
        """
        self._acceptable = None
        if not self.available:
            return
        taken = None if int(action_taken) == self.action else int(action_taken)
        if done.all():
            self.action = DONE
            return
        try:
            with _deadline(REPLAN_TIMEOUT_S):
                self.action = self._check(self.bot.replan(taken), done)
        except Exception as e:  # noqa: BLE001
            self._recover(e, done)

    def acceptable(self) -> np.ndarray:
        """[NUM_ACTIONS] bool acceptable actions in the current state (all True when the
        oracle is unavailable)."""
        if self._acceptable is not None:
            return self._acceptable
        acc = np.full(NUM_ACTIONS, not self.available)
        if self.available:
            acc[self.action] = True
            if self.ties and self.action in (LEFT, RIGHT, FORWARD):
                try:
                    ties = navigation_ties(self.bot, self.env)
                except Exception:  # noqa: BLE001 - the bot's own search asserts
                    ties = None
                acc[list(ties or ())] = True
        self._acceptable = acc
        return acc
