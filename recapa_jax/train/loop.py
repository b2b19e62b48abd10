"""The training loop: stage 1 (contrastive pre-training of the window encoders), then
stage 2 (joint fine-tuning under L_total), optionally split into phases with different
frozen groups (the Separate-* stage orders).

Steps are numbered globally from 0 across stages; step s draws its batch from
``fold_in(data_key, s)`` and its loss noise from ``fold_in(train_key, s)``, so a run that
is killed and resumed from a checkpoint repeats exactly the losses of an uninterrupted
run. Each phase starts a fresh optimiser state (its own warm-up + cosine schedule); a
checkpoint taken after step s holds the optimiser state of the phase of step s - 1.

Validation (``val_fn`` given; stage 2 only, :class:`_Validation`): every ``val_every``
stage-2 steps and at its end; the best parameters are returned, ``patience`` validations
without a better value stop the run. A resumed run validates, stops and returns as an
uninterrupted one.

Preemption: a SIGTERM or SIGINT during the steps finishes the current step, saves a
checkpoint, prints one line (where it stopped, how to resume) and raises
:class:`Preempted` (exit code 128 + the signal: 143 / 130); the rerun resumes there.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import signal
import sys
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from recapa_jax.data.sequences import packing_for
from recapa_jax.data.windows import NegativeFn, validate_episodes
from recapa_jax.episodes import Episodes
from recapa_jax.models.recapa import Recapa, init_params
from recapa_jax.train.checkpoint import Checkpointer, CheckpointError
from recapa_jax.train.config import TrainConfig, TrainingConfig
from recapa_jax.train.logging import MetricLogger
from recapa_jax.train.optim import lr_schedule, make_optimizer, stage_frozen
from recapa_jax.train.sharding import barrier, check_divisible, make_mesh, replicate, replicated
from recapa_jax.train.state import TrainState, run_keys
from recapa_jax.train.step import make_sample_fn, make_train_step


@dataclass(frozen=True)
class Phase:
    index: int
    stage: int
    start: int
    steps: int
    frozen: tuple[str, ...]

    @property
    def end(self) -> int:
        return self.start + self.steps


def steps_per_epoch(episodes: Episodes, tc: TrainConfig, model_cfg=None) -> int:
    """Train steps that see the training set once: ceil(valid steps / batch_size) (a
    batch holds ``batch_size`` windows, each anchored at one valid step); with an episode
    memory (``model_cfg.memory``) the packed rows over ``sequence_rows`` rows per step
    (:func:`recapa_jax.data.sequences.row_schedule`'s epoch)."""
    if model_cfg is not None and model_cfg.memory != "none":
        return max(1, int(packing_for(episodes, tc.seed).ep.shape[0]) // tc.sequence_rows)
    return max(1, math.ceil(int(np.asarray(episodes.valid).sum()) / tc.batch_size))


def resolve_epochs(cfg: TrainingConfig, episodes: Episodes) -> TrainingConfig:
    """``cfg`` with ``train.stage2_epochs`` (when > 0) turned into ``train.stage2_steps``
    on these episodes: what :func:`train` runs and checks checkpoints against (pass the
    result to :func:`load_checkpoint`)."""
    cfg = as_training_config(cfg)
    tc = cfg.train
    if not tc.stage2_epochs:
        return cfg
    steps = math.ceil(tc.stage2_epochs * steps_per_epoch(episodes, tc, cfg.model))
    return cfg.replace(train=tc.replace(stage2_steps=steps))


def build_phases(cfg: TrainConfig) -> list[Phase]:
    """Stage 1 (if any steps) then the stage-2 phase(s)."""
    phases, start = [], 0
    if cfg.stage1_steps:
        phases.append(Phase(0, 1, 0, cfg.stage1_steps, ()))
        start = cfg.stage1_steps
    stage2 = cfg.stage2_phases or (((cfg.stage2_steps, cfg.frozen),) if cfg.stage2_steps else ())
    for n, frozen in stage2:
        phases.append(Phase(len(phases), 2, start, n, tuple(frozen)))
        start += n
    return phases


def phase_of(phases: list[Phase], step: int) -> Phase:
    for ph in phases:
        if ph.start <= step < ph.end:
            return ph
    raise ValueError(f"step {step} outside the run's {phases[-1].end} steps")


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Preempted(SystemExit):
    """Training stopped by a signal after saving a checkpoint; ``code`` 128 + signal."""


@contextlib.contextmanager
def _catch_stop_signals():
    """While active, SIGTERM / SIGINT append their number to the yielded list instead of
    ending the process; the first restores the previous handlers, so a second acts as
    usual. Outside the main thread (no handlers can be installed) nothing is caught."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    previous = {s: signal.getsignal(s) or signal.SIG_DFL for s in STOP_SIGNALS}

    def handler(signum, frame):
        caught.append(signum)
        for s, h in previous.items():
            signal.signal(s, h)

    for s in STOP_SIGNALS:
        signal.signal(s, handler)
    try:
        yield caught
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _stop_requested(caught: list, step: int, every: int) -> bool:
    """Whether a stop signal reached this process (with several processes: any of them,
    asked every ``every`` steps so that all stop after the same step)."""
    if jax.process_count() == 1:
        return bool(caught)
    if step % every:
        return False
    return bool(np.any(multihost_utils.process_allgather(np.int32(bool(caught)))))


@dataclass(frozen=True)
class TrainProgress:
    """How far a run trained: ``steps`` done (global, both stages), ``epochs`` of stage 2
    done (its steps / ``steps_per_epoch``), the validation curve ``[(step, value)]``
    (``step``: steps done when measured), the step of the best value (None: no
    validation) and its epoch, and whether ``patience`` stopped the run."""

    steps: int
    epochs: float
    steps_per_epoch: int
    val_curve: tuple = ()
    best_step: int | None = None
    best_epoch: float | None = None
    stopped_by_patience: bool = False

    @property
    def flattened_at(self) -> int | None:
        """Where the validation curve flattened: the step of its best value."""
        return self.best_step

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "val_curve": [list(p) for p in self.val_curve]}


@dataclass
class TrainResult:
    """``state``: the last step's, except that its params are the best validated ones
    when validating."""

    state: TrainState
    history: list  # [(step, {metric: float})]
    model: Recapa
    config: TrainingConfig
    stopped_early: bool  # by stop_after
    trace_counts: dict  # {"phase i train/sample": traces}
    progress: TrainProgress | None = None
    forward: dict | None = None  # the forward head's fit (train/forward.py), when fitted
    forward_states: dict | None = None  # its held-out policy states (the action tier's fit)

    @property
    def params(self):
        return self.state.params

    def losses(self, name: str = "loss") -> np.ndarray:
        return np.array([m[name] for _, m in self.history])


def as_training_config(cfg) -> TrainingConfig:
    """A :class:`TrainingConfig` from itself or from an experiment config's sections."""
    if isinstance(cfg, TrainingConfig):
        return cfg
    if hasattr(cfg, "training"):
        return cfg.training()
    raise TypeError(f"expected a TrainingConfig or an ExperimentConfig, got {type(cfg).__name__}")


def train(
    cfg: TrainingConfig,
    episodes: Episodes,
    *,
    neg_fn: NegativeFn | None = None,
    workdir: str | None = None,
    mesh=None,
    stop_after: int | None = None,
    model: Recapa | None = None,
    initial_params: dict | None = None,
    val_fn: Callable[[dict], float] | None = None,
) -> TrainResult:
    """Train ReCAPA on ``episodes`` (every process passes the same ones).

    ``cfg``: an :class:`~recapa_jax.config.ExperimentConfig` passes ``cfg.training()``.
    ``neg_fn``: hard negatives ``(key, actions [B, W], valid [B, W], N) -> (neg [B, N, W],
    kind [B, N])``; None = in-batch negatives only. ``workdir``: checkpoints (the newest
    intact one is resumed, see :func:`_resume`) and TensorBoard events (``tb``). ``mesh``: a
    1-D ``data`` mesh (default: every device). ``stop_after``: stop (as if killed, no final
    checkpoint) before this step. ``model``: a :class:`Recapa` with a custom text encoder.
    ``initial_params``: fine-tune these. ``val_fn``: ``params -> float``, higher is better
    (module docstring), given exactly when ``train.val_fraction`` > 0.
    """
    cfg = resolve_epochs(cfg, episodes)
    tc = cfg.train
    if (val_fn is None) != (tc.val_fraction == 0):
        raise ValueError(f"train.val_fraction={tc.val_fraction} needs a val_fn exactly when > 0")
    validate_episodes(episodes, cfg.model)
    mesh, model = _mesh_and_model(cfg, mesh, model)
    check_divisible(tc.batch_size, mesh)
    keys = run_keys(tc.seed)
    phases = build_phases(tc)
    params = _initial_params(model, keys, mesh, initial_params)
    episodes_dev = replicate(episodes, mesh)
    packing = None if cfg.model.memory == "none" else packing_for(episodes, tc.seed)
    ckpt, start, state, curve = _resume(workdir, cfg, phases, params, keys, mesh)
    val = None if val_fn is None else _Validation(val_fn, cfg, workdir, mesh, start, curve, params)
    # TensorBoard events from process 0 only (the others write nothing of their own)
    log_dir = os.path.join(workdir, "tb") if workdir and jax.process_index() == 0 else None
    logger = MetricLogger(log_dir, phases[-1].end, start, tc.progress)
    trace_counts, stopped, last_saved, done, preempted = {}, False, start, start, False
    converged = val is not None and val.converged

    with warnings.catch_warnings(), _catch_stop_signals() as caught:
        # CPU cannot always reuse donated buffers; that is harmless.
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        # none when resumed after patience ran out
        for ph in [] if converged else [ph for ph in phases if ph.end > start]:
            fns = (model, neg_fn, keys, mesh, packing, episodes_dev)
            state, sample_c, train_c, counts = _start_phase(cfg, ph, params, state, start, *fns)
            trace_counts.update(counts)
            schedule = lr_schedule(tc, ph.steps)
            for s in range(max(start, ph.start), ph.end):
                if stopped := stop_after is not None and s >= stop_after:
                    break
                state, metrics = train_c(state, sample_c(episodes_dev, state.step))
                logger.record(s, metrics)
                done = s + 1
                if done % tc.log_every == 0:
                    lr = float(schedule(s - ph.start))
                    logger.flush({"train/lr": lr, "train/stage": ph.stage})
                due = (done - tc.stage1_steps) % tc.val_every == 0 or done == phases[-1].end
                if val is not None and ph.stage == 2 and due:
                    val.measure(done, state.params, logger)
                    converged = val.converged
                preempted = _stop_requested(caught, done, tc.log_every)
                if ckpt is not None and (preempted or converged or ckpt.manager.should_save(done)):
                    _save(ckpt, val, logger, done, state, ph.index)
                    last_saved = done
                if preempted or converged:
                    break
            if stopped or preempted or converged:
                break
    logger.flush()
    preempted = preempted or _stop_requested(caught, 0, 1)  # caught after the last step
    final = _host_step(state)
    if ckpt is not None and not stopped and final != last_saved:
        _save(ckpt, val, logger, final, state, phases[-1].index)
    for closing in filter(None, (ckpt, val, logger)):
        closing.close()
    if preempted:
        _stop_for_signal(caught, done, phases[-1].end, ckpt)
    progress = _progress(final, episodes, cfg, curve, val, converged)
    if val is not None and val.best is not None:
        state = state.replace(params=val.best)
    return TrainResult(state, logger.history, model, cfg, stopped, trace_counts, progress)


def _mesh_and_model(cfg: TrainingConfig, mesh=None, model: Recapa | None = None):
    """The given mesh and model, or every device and ``Recapa(cfg.model)``."""
    model = Recapa(cfg.model) if model is None else model
    if model.config != cfg.model:
        raise ValueError("the model's config differs from cfg.model")
    return make_mesh() if mesh is None else mesh, model


def _save(ckpt: Checkpointer, val, logger, step: int, state: TrainState, phase: int) -> None:
    logger.flush()
    extra = {"phase": phase}
    if val is not None:
        val.save(step, extra)  # committed first: a checkpoint always has its best
    ckpt.save(step, state, extra)


def _initial_params(model: Recapa, keys: dict, mesh, initial_params=None):
    """Fresh parameters from the run's init key (or ``initial_params``), replicated."""
    if initial_params is not None:
        return replicate(initial_params, mesh)
    return jax.jit(lambda: init_params(keys["init"], model), out_shardings=replicated(mesh))()


def _resume(workdir, cfg: TrainingConfig, phases, params, keys, mesh):
    """The run's Checkpointer (None without a workdir) and what it resumes: (ckpt, steps
    done, state or None, the validation curve so far). The newest intact checkpoint is
    taken (a corrupt newer one is skipped with a warning and moved aside: this run saves
    that step again); a config mismatch raises."""
    if workdir is None:
        return None, 0, None, []
    tc = cfg.train
    barrier("recapa_checkpointer")  # orbax's first collective: every process present
    directory = os.path.join(workdir, "checkpoints")
    ckpt = Checkpointer(directory, cfg.to_dict(), tc.checkpoint_every, tc.keep)
    single = jax.process_count() == 1
    found = ckpt.restore_latest(
        lambda step: _target_state(tc, phases, params, keys, step, mesh), move_aside_corrupt=single
    )
    if found is None:
        return ckpt, 0, None, []
    if found.skipped and not single:
        barrier(f"recapa_checkpoint_restored_{found.step}")
        if jax.process_index() == 0:
            ckpt.move_aside(found.skipped)
        barrier(f"recapa_checkpoint_moved_{found.step}")
        ckpt.manager.reload()
    curve = [(int(a), float(v)) for a, v in found.meta["extra"].get("val_curve", [])]
    return ckpt, found.step, found.state, curve


def _start_phase(cfg, ph: Phase, params, state, start, model, neg_fn, keys, mesh, packing, eps):
    """The phase's state (a fresh optimiser state at its start), its sample and train
    functions compiled ahead (one trace each; stage 2 of an episode memory samples packed
    rows) and their trace counts; then the processes line up, so that the first
    cross-process collective does not wait on a slower compile."""
    tc = cfg.train
    opt = make_optimizer(tc, ph.steps, stage_frozen(ph.stage, ph.frozen, params), params)
    if state is None or start <= ph.start:
        base = params if state is None else state.params
        state = _fresh_state(base, opt, keys["train"], ph.start, mesh)
    train_fn = make_train_step(model, cfg.loss, opt, ph.stage, mesh)
    sample_fn = make_sample_fn(
        cfg.model,
        tc.batch_size,
        tc.num_negatives,
        neg_fn,
        keys["data"],
        ph.stage == 1,
        mesh,
        boundary_weight=tc.boundary_weight,
        packing=packing if ph.stage == 2 else None,
        sequence_rows=tc.sequence_rows,
    )
    sample_low = sample_fn.lower(eps, state.step)
    sample_c, train_c = sample_low.compile(), train_fn.lower(state, sample_low.out_info).compile()
    name = f"phase {ph.index}"
    counts = {f"{name} train": train_fn.trace_count(), f"{name} sample": sample_fn.trace_count()}
    barrier(f"recapa_train_phase_{ph.index}_compiled_{start}")
    return state, sample_c, train_c, counts


def _host_step(state: TrainState) -> int:
    return int(np.asarray(jax.device_get(state.step.addressable_data(0))))


def _progress(final: int, episodes, cfg: TrainingConfig, curve, val, converged) -> TrainProgress:
    tc = cfg.train
    spe = steps_per_epoch(episodes, tc, cfg.model)
    best_step = None if val is None else val.best_step
    return TrainProgress(
        steps=final,
        epochs=max(final - tc.stage1_steps, 0) / spe,
        steps_per_epoch=spe,
        val_curve=tuple(curve),
        best_step=best_step,
        best_epoch=None if best_step is None else (best_step - tc.stage1_steps) / spe,
        stopped_by_patience=converged,
    )


def _stop_for_signal(caught: list, done: int, total: int, ckpt) -> None:
    """One line (process 0) on where a signalled run stopped and how to resume, then
    :class:`Preempted` (exit code 128 + the signal)."""
    sig = caught[0] if caught else signal.SIGTERM
    where = "no checkpoint (no workdir): the steps are lost"
    if ckpt is not None:
        where = f"checkpoint in {ckpt.directory}; rerun the same command to resume"
    if jax.process_index() == 0:
        print(
            f"stopped by {signal.Signals(sig).name} after step {done} of {total}: {where}",
            file=sys.stderr,
            flush=True,
        )
    raise Preempted(128 + sig)


class _Validation:
    """Stage 2's validation (:func:`train`'s ``val_fn(params)``, the held-out accuracy):
    the curve [(steps done, value)] (a resumed run's, continued in place; saved into every
    checkpoint's metadata), the best value's params (a copy on device and, with a workdir,
    under ``workdir/BEST_DIR`` at every checkpoint's step), patience."""

    def __init__(self, val_fn, cfg, workdir, mesh, start: int, curve: list, params):
        self.fn, self.patience, self.mesh, self.curve = val_fn, cfg.train.patience, mesh, curve
        self.best, self.ckpt = None, None
        self.copy = jax.jit(lambda p: jax.tree.map(jnp.copy, p), out_shardings=replicated(mesh))
        if workdir is not None:
            best_dir = os.path.join(workdir, BEST_DIR)
            self.ckpt = Checkpointer(best_dir, cfg.to_dict(), 0, cfg.train.keep + 1)
            for s in self.ckpt.all_steps():  # from after the resumed step: redone, saved again
                if s > start:
                    self.ckpt.manager.delete(s)
            if curve:
                self.best = self.ckpt.restore(start, _best_state(params, 0, mesh))[0].params

    @property
    def converged(self) -> bool:
        curve, patience = self.curve, self.patience
        return bool(patience and curve and len(curve) - 1 - _best_index(curve) >= patience)

    @property
    def best_step(self) -> int | None:
        return self.curve[_best_index(self.curve)][0] if self.curve else None

    def measure(self, done: int, params, logger) -> None:
        self.curve.append((done, float(self.fn(params))))
        logger.validation(*self.curve[-1])
        if _best_index(self.curve) == len(self.curve) - 1:
            self.best = self.copy(params)  # not donated: the next step reuses the buffers

    def close(self) -> None:
        if self.ckpt is not None:
            self.ckpt.close()

    def save(self, step: int, extra: dict) -> None:
        """The curve into the checkpoint's ``extra``; the best params saved and committed."""
        extra["val_curve"] = self.curve
        if self.best is not None and self.ckpt is not None:
            self.ckpt.save(step, _best_state(self.best, self.best_step, self.mesh))
            self.ckpt.wait()


def _best_index(curve) -> int:
    """The first best value's index (a tie is no improvement)."""
    return int(np.argmax([v for _, v in curve]))


BEST_DIR = "best_checkpoints"


def _best_state(params, step: int, mesh) -> TrainState:
    """Best validated params as a TrainState (what ``BEST_DIR`` holds): ``step`` the
    validation's; placeholders for the optimiser state and key (a resumed run takes them
    from the main checkpoint: this one is a third of its size)."""
    put = lambda x: replicate(np.int32(x), mesh)
    return TrainState(step=put(step), params=params, opt_state=put(0), key=put(0))


def _fresh_state(params, opt, train_key, step: int, mesh) -> TrainState:
    opt_state = jax.jit(opt.init, out_shardings=replicated(mesh))(params)
    return TrainState(
        step=replicate(np.int32(step), mesh),
        params=params,
        opt_state=opt_state,
        key=replicate(np.asarray(train_key), mesh),
    )


def _target_state(tc, phases, params, keys, step: int, mesh) -> TrainState:
    """A state of the structure a checkpoint taken after ``step`` steps holds (the
    optimiser of the phase of step - 1)."""
    ph = phase_of(phases, step - 1) if step > 0 else phases[0]
    opt = make_optimizer(tc, ph.steps, stage_frozen(ph.stage, ph.frozen, params), params)
    return _fresh_state(params, opt, keys["train"], 0, mesh)


def load_checkpoint(
    cfg: TrainingConfig,
    workdir: str,
    step: int | None = None,
    mesh=None,
    model: Recapa | None = None,
    best: bool = False,
) -> TrainState:
    """Restore the TrainState saved under ``workdir/checkpoints``, checking config, tree,
    shapes and fingerprint: the newest intact step when ``step`` is None (a corrupt newer
    one is skipped with a warning line), else exactly ``step``; with ``best``, its params
    are the best validated ones saved with that step (what :func:`train` returned). A
    ``train.stage2_epochs`` config must come resolved (:func:`resolve_epochs`). Raises
    CheckpointError (CheckpointMismatchError / CheckpointCorruptError). Writes nothing."""
    cfg = as_training_config(cfg)
    mesh, model = _mesh_and_model(cfg, mesh, model)
    tc = cfg.train
    directory = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint under {os.path.abspath(directory)}")
    ckpt = Checkpointer(directory, cfg.to_dict(), 0, tc.keep, create=False)
    keys = run_keys(tc.seed)
    params = functools.cache(lambda: _initial_params(model, keys, mesh))  # once a config matched
    make_target = lambda s: _target_state(tc, build_phases(tc), params(), keys, s, mesh)

    with contextlib.closing(ckpt):
        if step is None:
            found = ckpt.restore_latest(make_target, min_step=0)
            if found is None:
                raise CheckpointError(f"no checkpoint under {ckpt.directory}")
            state = found.state
        elif step not in ckpt.all_steps():
            have = ", ".join(map(str, ckpt.all_steps())) or "none"
            raise CheckpointError(
                f"no checkpoint step {step} under {ckpt.directory} (steps: {have})"
            )
        else:
            ckpt.check_config(ckpt.read_meta(step), step)  # before building anything
            state, _ = ckpt.restore(step, make_target(step))
    if best:
        step = _host_step(state)
        best_dir = os.path.abspath(os.path.join(workdir, BEST_DIR))
        if not os.path.isdir(best_dir) or str(step) not in os.listdir(best_dir):
            raise CheckpointError(f"no best validated params of step {step} under {best_dir}")
        with contextlib.closing(Checkpointer(best_dir, cfg.to_dict(), 0, create=False)) as bc:
            kept, _ = bc.restore(step, _best_state(params(), 0, mesh))
        state = state.replace(params=kept.params)
    return state
