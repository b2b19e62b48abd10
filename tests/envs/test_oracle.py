"""The expert solves the tasks, a random policy does not, and the expert recovers.

Sample sizes (fixed seeds: the pool in conftest.py, so results are reproducible).
Measured cost on the shared 2-core CPU: about 12 ms per environment step (32
physics substeps), so a horizon-12 episode (55 oracle steps on average, 66 at
most) costs ~0.8 s; 100 of them would take ~80 s on their own.

- horizons 1, 2, 4: 100 tasks each, >= 99% solved (at most one failure);
- horizons 8, 12 (``slow``): 50 tasks each, >= 99% solved (so no failure at all);
- random policy, horizon 4: 48 tasks, full time limit, <= 5% solved;
- one injected wrong action at step 2 of 32 oracle episodes of horizon 2.

The oracle sweep runs each horizon's episodes in batches of 50 through one
compiled ``while_loop`` that stops when every episode in the batch has ended
(the time limit of the longest horizon is 128 steps; a fixed-length scan would
spend most of its time stepping finished episodes). Episodes of horizon h in the
horizon-1..12 configuration are drawn exactly as in ``make(..., horizon=h)``: the
horizon is sampled first, everything else from independent keys.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax import rollout
from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs import skills, taxonomy

BATCH = 50
SHORT = {1: 100, 2: 100, 4: 100}
LONG = {8: 50, 12: 50}
MIN_SUCCESS = 0.99


@pytest.fixture(scope="module")
def oracle_until_done(sweep_env):
    """jit: states [B] -> (success [B], length [B], oracle-step errors [B])."""
    env = sweep_env

    def oracle_actions(states):
        return jax.vmap(lambda ws: oracle_lib.oracle(env.layout, ws)[0])(states.pipeline_state)

    @jax.jit
    def run(states):
        B = states.reward.shape[0]

        def cond(c):
            s, t, _ = c
            return (s.done < 0.5).any() & (t < env.max_steps)

        def body(c):
            s, t, n_err = c
            live = s.done < 0.5
            s = jax.vmap(env.step)(s, oracle_actions(s))
            n_err = n_err + (s.info["error_action"] & live)
            return s, t + 1, n_err

        s, _, n_err = jax.lax.while_loop(
            cond, body, (states, jnp.int32(0), jnp.zeros(B, jnp.int32))
        )
        ws = s.pipeline_state
        return ws.success, ws.t, n_err

    return run


def _oracle_sweep(pool, run, sizes):
    report = {}
    for h, n in sizes.items():
        idx = pool.where(pool.horizon == h, n)
        succ, length, n_err = [], [], []
        for start in range(0, n, BATCH):
            part = idx[start : start + BATCH]
            part = np.concatenate([part, np.repeat(part[-1:], BATCH - len(part))])  # fixed shape
            s, L, e = (np.asarray(v)[: min(BATCH, n - start)] for v in run(pool.take(part)))
            succ.append(s)
            length.append(L)
            n_err.append(e)
        succ, length, n_err = map(np.concatenate, (succ, length, n_err))
        report[h] = dict(
            n=n,
            success=float(succ.mean()),
            mean_len=float(length.mean()),
            max_len=int(length.max()),
            oracle_error_steps=int(n_err.sum()),
            steps=int(length.sum()),
            failed=idx[~succ].tolist(),
        )
    print("\noracle sweep:", report)
    return report


def _check(report):
    for h, r in report.items():
        assert r["success"] >= MIN_SUCCESS, (
            f"horizon {h}: oracle solved {r['success']:.3f} of {r['n']} ({r})"
        )
        # the labeller agrees with the expert: its steps are (almost) never errors
        assert r["oracle_error_steps"] <= 0.01 * r["steps"], f"horizon {h}: {r}"
        # and it is efficient: well inside the time limit of extra + 10 per subgoal
        assert r["max_len"] <= 8 + 8 * h, f"horizon {h}: {r}"


def test_oracle_solves_short_horizons(pool, oracle_until_done):
    _check(_oracle_sweep(pool, oracle_until_done, SHORT))


@pytest.mark.slow
def test_oracle_solves_long_horizons(pool, oracle_until_done):
    _check(_oracle_sweep(pool, oracle_until_done, LONG))


# ------------------------------------------------------------------ random --
RANDOM_H, RANDOM_N = 4, 48


@pytest.fixture(scope="module")
def random_logs(pool):
    env = pool.env
    idx = pool.where(pool.horizon == RANDOM_H, RANDOM_N)
    limit = env.config.extra_steps + env.config.steps_per_subgoal * RANDOM_H
    run = rollout.make_runner(env, rollout.random_policy(env), limit)
    return jax.tree.map(np.asarray, run(pool.keys[idx]))


def test_random_policy_solves_almost_none(random_logs):
    logs = random_logs
    assert (logs.num_subgoals == RANDOM_H).all(), "rollout's reset key derivation changed"
    assert logs.success.mean() <= 0.05, logs.success.mean()
    # every failed episode is explained by a taxonomy tag (the time limit: timeout)
    failed = ~logs.success
    assert (logs.failure_tag[failed] >= 0).all()
    # and the random agent's steps are labelled as errors, almost all of them
    assert logs.error_action[logs.valid].mean() > 0.9


# --------------------------------------------------------------- injection --
INJECT_H, INJECT_N, INJECT_STEP = 2, 32, 2


@pytest.fixture(scope="module")
def injected_logs(pool):
    env = pool.env
    idx = pool.where(pool.horizon == INJECT_H, INJECT_N)
    limit = env.config.extra_steps + env.config.steps_per_subgoal * INJECT_H
    run = rollout.make_runner(
        env, rollout.oracle_policy(env), limit, rollout.Perturbation(inject_step=INJECT_STEP)
    )
    return jax.tree.map(np.asarray, run(pool.keys[idx]))


def test_injected_wrong_action_is_labelled(injected_logs):
    logs = injected_logs
    k = INJECT_STEP
    assert (logs.num_subgoals == INJECT_H).all(), "rollout's reset key derivation changed"
    # the episode was still running at step k (an oracle needs >= 4 steps per PUT)
    assert logs.valid[:, k].all()
    assert logs.injected[:, k].all() and logs.injected.sum() == len(logs.success)
    # the executed action is not what the oracle would do, and is labelled an error
    assert (logs.executed[:, k] != logs.oracle_action[:, k]).all()
    assert logs.error_action[:, k].all()
    # before it, the oracle's own steps are clean
    assert not logs.error_action[:, :k].any()


def test_oracle_recovers_from_one_wrong_action(injected_logs):
    logs = injected_logs
    k = INJECT_STEP
    done_injected = logs.executed[:, k] == skills.DONE
    # a wrong "done" ends the episode (premature termination): nothing to recover
    assert (~logs.success[done_injected]).all()
    assert (logs.failure_tag[done_injected] == taxonomy.PREMATURE_TERMINATION).all()
    assert (logs.length[done_injected] == k + 1).all()
    # any other wrong action: the oracle continues from the perturbed world and succeeds
    rec = ~done_injected
    assert rec.sum() >= INJECT_N // 2
    assert logs.success[rec].mean() >= MIN_SUCCESS, logs.success[rec]
    assert (logs.failure_tag[rec & logs.success] == taxonomy.NONE).all()


# -------------------------------------------------------------------- slip --
SLIP_WINDOW = 4


@pytest.fixture(scope="module")
def slip_logs(pool):
    """The oracle on the injection test's tasks, clean and in the slip regime, through
    one compiled runner (the slip window is a traced number)."""
    env = pool.env
    idx = pool.where(pool.horizon == INJECT_H, INJECT_N)
    limit = env.config.extra_steps + env.config.steps_per_subgoal * INJECT_H
    run = rollout.make_runner(env, rollout.oracle_policy(env), limit)
    clean = jax.tree.map(np.asarray, run(pool.keys[idx]))
    slip = run(pool.keys[idx], perturbation=rollout.Perturbation(slip_window=SLIP_WINDOW))
    assert run.trace_count() == 1
    return clean, jax.tree.map(np.asarray, slip)


def test_the_slip_is_one_wrong_state_changing_action(slip_logs):
    clean, slip = slip_logs
    assert not clean.injected.any()
    n = slip.injected.sum(1)
    assert (n <= 1).all() and n.mean() > 0.5, n  # at most one; most episodes slip
    for i in np.flatnonzero(n):
        t = int(slip.injected[i].argmax())
        assert t >= 1 and slip.error_action[i, t]
        verb, _, _, _ = skills.decode(slip.executed[i, t])
        assert int(verb) in (skills.PICK, skills.PLACE, skills.OPEN, skills.TOGGLE)
        assert slip.executed[i, t] != slip.oracle_action[i, t]
        # the slip has a stream of its own: before it the episode is the clean one
        assert (slip.executed[i, :t] == clean.executed[i, :t]).all()
    # an episode that never slipped is the clean episode
    same = n == 0
    assert (slip.executed[same] == clean.executed[same]).all()
