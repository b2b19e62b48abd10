"""The BabyAI suite and the host runner: StepLogs fields and shapes, one compilation for
several parameter sets and regimes, injected steps labelled errors, the override ledger,
the bot through the host runner (zero error labels, success), degraded markers, the
success summary's keys, disjoint seed blocks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax import config, host_rollout, pipeline, rollout, suites
from recapa_jax.envs import babyai, taxonomy
from recapa_jax.envs.babyai.config import BabyAIConfig
from recapa_jax.models.recapa import Recapa, init_params

N, CAP = 4, 10
S, LP, LS = 4, 72, 17


@pytest.fixture(scope="module")
def cfg():
    return config.build_config(
        "babyai_tiny", [f"eval.episodes={N}", f"env.max_steps={CAP}", "train.progress=false"]
    )


@pytest.fixture(scope="module")
def suite():
    return suites.get("babyai")


@pytest.fixture(scope="module")
def model_and_params(cfg):
    model = Recapa(cfg.model)
    # jitted: eager init dispatches op by op (40 s here); the compile is cached on disk
    return model, jax.jit(lambda: init_params(jax.random.PRNGKey(0), model))()


@pytest.fixture(scope="module")
def runs(cfg, suite, model_and_params):
    """The ReCAPA policy (correction on) on N GoToSeq tasks: two parameter sets, clean,
    then injection, all through one evaluator."""
    model, params = model_and_params
    run = suite.evaluator(cfg, model, cfg.correction)
    tasks = suite.eval_tasks(cfg)
    a = run(params, tasks)
    other = jax.tree.map(lambda x: x * 0.5, params)
    b = run(other, tasks)
    inj = run(params, tasks, rollout.Perturbation(inject_prob=1.0))
    # a second evaluator of the same model and correction structure reuses the compile
    again = suite.evaluator(cfg, model, cfg.correction)
    a2 = again(params, tasks)
    return dict(a=a, b=b, inj=inj, a2=a2, run=run, again=again, tasks=tasks)


def test_resolve_fills_the_derived_sizes(cfg):
    m = cfg.model
    assert (m.obs_dim, m.num_actions, m.vocab_size) == (150, 7, babyai.VOCAB_SIZE)
    assert m.max_text_len == max(cfg.env.prompt_len, cfg.env.subgoal_len)
    with pytest.raises(config.ConfigError, match="derived"):
        config.build_config("babyai_tiny", ["model.obs_dim=3"])
    with pytest.raises(ValueError, match="BabyAI-GoToSq"):
        config.build_config("babyai_tiny", ["env.level=BabyAI-GoToSq-v0"])


def test_step_logs_fields_and_shapes(runs):
    lg = runs["a"]
    t = lg.valid.shape[1]
    assert lg.valid.shape == (N, t) and 1 <= t <= CAP
    for name in (
        "action",
        "executed",
        "injected",
        "valid",
        "error_action",
        "error_subgoal",
        "action_ok",
        "oracle_action",
        "subgoal",
        "marker_subgoal",
    ):
        x = getattr(lg, name)
        assert isinstance(x, np.ndarray) and x.shape == (N, t), name
    assert lg.obs.shape == (N, t, 150) and lg.obs.dtype == np.float32
    for name, shape in (
        ("success", (N,)),
        ("length", (N,)),
        ("num_subgoals", (N,)),
        ("failure_tag", (N,)),
        ("flags", (N, 5)),
        ("prompt_tokens", (N, LP)),
        ("subgoal_tokens", (N, S, LS)),
        ("family", (N, S)),
        ("subgoal_done", (N, S)),
        ("template", (N, S)),
    ):
        assert getattr(lg, name).shape == shape, name
    # every episode ran to the cap (a random policy does not finish GoToSeq in 10 steps)
    assert (lg.length == lg.valid.sum(1)).all()
    assert not lg.injected.any()
    assert (lg.executed == lg.action).all()
    assert (lg.marker_subgoal == lg.subgoal).all()  # exact markers in the clean regime
    assert ((lg.oracle_action >= 0) == lg.valid).all()
    # the ReCAPA policy's decisions and the override ledger's labels
    ex = lg.extras
    assert ex["tier"].shape == (N, t)
    assert ex["decision_actions"].shape == ex["decision_ok"].shape == (N, t, 3)
    assert ex["decision_ok"].dtype == np.bool_
    final_ok = ex["decision_ok"][..., 2][lg.valid]
    assert (final_ok == ~lg.error_action[lg.valid]).all()  # the final choice was executed


def test_one_compile_for_every_parameter_set_and_regime(runs):
    a, b = runs["a"], runs["b"]
    assert runs["run"].trace_count() == 1
    assert runs["again"].trace_count() == 1
    np.testing.assert_array_equal(runs["a2"].executed, a.executed)  # deterministic
    assert (a.extras["align_subgoal"] != b.extras["align_subgoal"]).any()


def test_injected_steps_are_labelled_errors(runs):
    lg = runs["inj"]
    assert lg.injected[lg.valid].all()  # probability 1: every step
    assert lg.error_action[lg.injected].all()
    assert not lg.injected[~lg.valid].any()


def test_summary_has_the_pipelines_keys(cfg, suite, runs):
    summ = suite.summarize_success(runs["a"], seed=0)
    for k in pipeline.SUMMARY_KEYS:
        assert k in summ, k
    assert summ["by_template"]["seen"] == summ["overall"]
    assert summ["by_template"]["held_out"]["value"] is None
    assert set(summ["by_family"]) <= set(babyai.KIND_NAMES)
    assert summ["steps"] == int(runs["a"].valid.sum())
    assert set(summ["failure_taxonomy"]) >= set(babyai.TAGS)
    out = pipeline.run_summary(cfg, runs["a"], "on", 0)
    assert set(out["metrics"]) == {"action", "subgoal"}


def test_perturbations_of_the_regimes(cfg, suite):
    e = cfg.eval
    assert suite.perturbation_of(cfg, "clean") == rollout.Perturbation(
        inject_step=-1, marker_delay_steps=e.markers_delay_steps
    )
    assert suite.perturbation_of(cfg, "injection").inject_prob == pytest.approx(e.injection_prob)
    m = suite.perturbation_of(cfg, "markers")
    assert (m.marker_drop, m.marker_delay) == (e.markers_drop, e.markers_delay)
    assert suite.perturbation_of(cfg, "slip").slip_window == e.slip_window >= 1
    nm = suite.perturbation_of(cfg, "no_markers")
    assert (nm.marker_drop, nm.marker_delay, nm.slip_window) == (1.0, 0.0, 0)
    assert all(suite.perturbation_of(cfg, r).slip_window == 0 for r in ("clean", "markers"))
    with pytest.raises(ValueError, match="slip_window"):
        rollout.Perturbation(slip_window=-1).validate()


def test_seed_blocks_are_disjoint(cfg, suite):
    blocks = {
        (s, role): babyai.episode_seeds(
            cfg.data.demos if role == "train" else 50, suites.babyai.seed_block(c, role)
        )
        for s in (0, 1, 2)
        for c in [config.with_seed(cfg, s)]
        for role in suites.babyai.ROLES
    }
    keys = list(blocks)
    for i, a in enumerate(keys):
        for b in keys[i + 1 :]:
            babyai.check_disjoint(blocks[a], blocks[b], f"{a} and {b}")
    assert (suite.eval_tasks(cfg) == blocks[(0, "eval")][:N]).all()


# ---- the bot through the host runner --------------------------------------------------
def bot_policy():
    def init(params, key, view):
        return jnp.int32(0)

    def act(params, carry, view, key):
        return jnp.maximum(view["oracle_action"], 0), carry + 1, {}

    return rollout.Policy(init, act, privileged=True)


# short bot episodes (26, 17, 11 and 18 steps; 4, 2, 2, 2 clauses)
BOT_SEEDS = np.array([4, 8, 17, 38], np.int64)
SLIP_WINDOW = 5


def bot_runner(pert=rollout.Perturbation()):
    env = BabyAIConfig(level="BabyAI-GoToSeq-v0", max_steps=200, num_workers=1)
    make_venv = suites.babyai.venv_factory(env, marker_seed=0)
    return host_rollout.make_host_runner(make_venv, bot_policy(), 200, perturbation=pert)


@pytest.fixture(scope="module")
def bot_logs():
    run = bot_runner()
    clean = run(BOT_SEEDS)
    inj = run(BOT_SEEDS, perturbation=rollout.Perturbation(inject_prob=0.2))
    markers = run(BOT_SEEDS, perturbation=rollout.Perturbation(marker_drop=1.0))
    slip = run(BOT_SEEDS, perturbation=rollout.Perturbation(slip_window=SLIP_WINDOW))
    assert run.trace_count() == 1
    return clean, inj, markers, slip


def test_the_bot_succeeds_with_zero_error_labels(bot_logs):
    lg = bot_logs[0]
    assert lg.success.all()
    assert not lg.error_action.any() and not lg.error_subgoal.any()
    assert lg.action_ok[lg.valid].mean() > 0.9
    assert (lg.length == lg.valid.sum(1)).all() and (lg.failure_tag == -1).all()
    assert lg.valid.shape[1] == lg.length.max()  # stopped when every episode was done
    for i, n in enumerate(lg.num_subgoals):
        assert lg.subgoal_done[i, :n].all() and not lg.subgoal_done[i, n:].any()
    # the true subgoal (the first clause not verified yet) only moves forward
    for i, n in enumerate(lg.length):
        assert (np.diff(lg.subgoal[i, :n]) >= 0).all()
    assert (lg.subgoal[lg.valid] > 0).any()


def test_injection_with_the_bot_labels_exactly_the_injected_steps(bot_logs):
    lg = bot_logs[1]
    assert lg.injected.any()
    assert (lg.error_action == lg.injected).all()
    assert (lg.executed[~lg.injected & lg.valid] == lg.action[~lg.injected & lg.valid]).all()
    assert lg.success.all()  # the bot re-plans from wherever the injected action left it


def test_dropped_markers_never_advance(bot_logs):
    lg = bot_logs[2]
    assert lg.success.all()
    assert (lg.marker_subgoal[lg.valid] == 0).all()
    assert (lg.subgoal[lg.valid] > 0).any()


def test_the_slip_is_one_wrong_interaction_per_episode(bot_logs):
    """The slip regime forces exactly one pickup / drop / toggle that changes the grid
    and that the bot does not accept; before it the episode is the clean one."""
    clean, slip = bot_logs[0], bot_logs[3]
    assert (slip.injected.sum(1) == 1).all()  # every short bot episode slips, once
    ts = slip.injected.argmax(1)
    for i, t in enumerate(ts):
        assert t >= 1 and slip.error_action[i, t]
        assert slip.executed[i, t] in (babyai.obs.PICKUP, babyai.obs.DROP, babyai.obs.TOGGLE)
        assert slip.executed[i, t] != slip.action[i, t]
        assert (slip.executed[i, :t] == clean.executed[i, :t]).all()
    report = pipeline.slip_report(slip, "bot", seed=0, resamples=50)
    assert report["slipped"] == len(BOT_SEEDS) and report["episodes"] == len(BOT_SEEDS)
    assert report["recovery"]["value"] == pytest.approx(slip.success.mean())
    # the slip is each episode's first error, so it is the EPR case of every episode
    assert report["metrics"]["action"]["n_cases"] == len(BOT_SEEDS)


def test_draws_depend_on_the_task_not_on_the_batch(bot_logs):
    """Episode keys are fold_in(key, task seed): the same task gets the same injections
    whatever runs beside it, and a rerun gives the same logs."""
    inj = bot_logs[1]
    run = bot_runner()
    pert = rollout.Perturbation(inject_prob=0.2)
    pair = run(BOT_SEEDS[[2, 0]], perturbation=pert)
    for i, j in ((0, 2), (1, 0)):
        n = pair.length[i]
        assert n == inj.length[j]
        assert (pair.injected[i, :n] == inj.injected[j, :n]).all()
        assert (pair.executed[i, :n] == inj.executed[j, :n]).all()
    with pytest.raises(ValueError, match="max_steps"):
        host_rollout.make_host_runner(None, bot_policy(), 0)


# ---- env.max_steps = 0: each episode runs under the level's own limit ------------------
OWN_LEVEL, OWN_LIMIT = "BabyAI-GoToObj-v0", 64  # one 8 x 8 room, one clause


def spin_policy():
    def act(params, carry, view, key):
        return jnp.int32(babyai.obs.LEFT), carry, {}

    return rollout.Policy(lambda params, key, view: jnp.int32(0), act, privileged=True)


def test_own_limit_demos_keep_every_bot_success(suite, monkeypatch, tmp_path):
    c = config.build_config(
        "babyai_tiny",
        [f"env.level={OWN_LEVEL}", "env.max_steps=0", "env.num_workers=1", "data.demos=6"],
    )
    gen = babyai.generate_demos
    monkeypatch.setattr(babyai, "generate_demos", lambda *a, **k: gen(*a, **k, cache_dir=None))
    eps = suite.demonstrations(c, progress=False)
    assert eps.lengths.shape == (6,)  # the bot solves every GoToObj seed: none dropped
    assert eps.valid.shape[1] == eps.lengths.max()  # T = the longest episode
    # a level whose limit varies per mission (576 per navigation): the bound covers all
    cap = suites.babyai.step_cap(BabyAIConfig(level="BabyAI-GoToSeq-v0", max_steps=0))
    env = babyai.make_env("BabyAI-GoToSeq-v0")
    for seed in range(20):
        babyai.levels.quiet_reset(env, seed)
        assert env.max_steps <= cap
    assert suites.babyai.step_cap(c.env) >= OWN_LIMIT


def test_own_limit_evaluation_runs_to_the_level_limit(suite, model_and_params):
    env = BabyAIConfig(level=OWN_LEVEL, max_steps=0, num_workers=1)
    make_venv = suites.babyai.venv_factory(env, marker_seed=0)
    run = host_rollout.make_host_runner(make_venv, spin_policy(), suites.babyai.step_cap(env))
    lg = run(np.arange(3, dtype=np.int64))
    assert (lg.length == OWN_LIMIT).all() and lg.valid.shape[1] == OWN_LIMIT
    assert not lg.success.any() and lg.flags[:, taxonomy.TIMEOUT].all()
    assert (lg.failure_tag == taxonomy.LOOPING).all()  # the second spin, before the limit
    # the ReCAPA policy through the suite's evaluator: every episode succeeds or runs out
    c = config.build_config(
        "babyai_tiny",
        [f"env.level={OWN_LEVEL}", "env.max_steps=0", f"eval.episodes={N}", "train.progress=false"],
    )
    model, params = model_and_params
    lg = suite.evaluator(c, model, c.correction)(params, suite.eval_tasks(c))
    assert (lg.success | (lg.length == OWN_LIMIT)).all()


def test_on_policy_episodes_are_the_policys_own_labelled_by_the_bot(cfg, suite, model_and_params):
    """DAgger's data: fresh training-block tasks (no demonstration, evaluation or
    calibration seed; a new stretch per round), cut at ``train.on_policy_max_steps``,
    the executed actions as ``actions`` and the bot's advice as ``labels``."""
    model, params = model_and_params
    c = cfg.replace(train=cfg.train.replace(on_policy_max_steps=6))
    tasks = [suite.on_policy_tasks(c, N, r) for r in range(2)]
    demos = babyai.episode_seeds(c.data.demos, suite.seed_block(c, "train"))
    for other in (demos, suite.eval_tasks(c), suite.calibration_tasks(c), tasks[1]):
        babyai.check_disjoint(tasks[0], other)
    eps = suite.on_policy_episodes(c, model, params, c.correction, N, 0)
    logs = suite.evaluator(c, model, c.correction)(params, tasks[0])  # cut at CAP > 6
    valid = np.asarray(eps.valid)
    assert eps.max_steps <= 6 and valid[:, 0].all()
    executed, oracle = (
        np.asarray(x)[:, : eps.max_steps] for x in (logs.executed, logs.oracle_action)
    )
    np.testing.assert_array_equal(eps.lengths, valid.sum(1))
    np.testing.assert_array_equal(np.asarray(eps.actions)[valid], executed[valid])
    np.testing.assert_array_equal(eps.labels[valid], oracle[valid])
    assert ((eps.labels[valid] >= 0) & (eps.labels[valid] < babyai.NUM_ACTIONS)).all()
    # an untrained policy strays from the bot: the labels are not its own actions
    assert (eps.labels[valid] != np.asarray(eps.actions)[valid]).any()


def test_counterfactual_data_rows_are_the_rollouts_states(cfg, suite, monkeypatch):
    """The forward head's BabyAI data: every branched row replays to the state the
    rollout was in (the bot suggests the same there), its top-1 is the rollout's action,
    and each episode gives FORWARD_STATES_PER_EPISODE rows (3 here), in (episode, step)
    order."""
    monkeypatch.setattr(suite, "FORWARD_STATES_PER_EPISODE", 3)
    fcfg = cfg.replace(
        model=cfg.model.replace(forward_head=True), train=cfg.train.replace(forward_tasks=4)
    )
    model = Recapa(fcfg.model)
    params = jax.jit(lambda: init_params(jax.random.PRNGKey(1), model))()
    scores, labels = suite.counterfactual_data(fcfg, model, params, fcfg.correction, False)
    m, k = scores["cands"].shape
    assert labels["progress"].shape == (m, k, fcfg.model.forward_horizon)
    assert labels["acceptable"].shape == (m, k) and labels["acceptable"].any()
    assert labels["replay_matches_rollout"] == 1.0 and labels["top1_matches_rollout"] == 1.0
    _, per_episode = np.unique(scores["episode"], return_counts=True)
    assert per_episode.tolist() == [3, 3, 3, 3]  # of CAP = 10 steps each
    assert (np.diff(scores["episode"] * 100 + scores["step"]) > 0).all()  # row-major order
