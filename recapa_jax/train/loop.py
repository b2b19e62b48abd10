"""The training loop: stage 1 (contrastive pre-training of the window encoders), then
stage 2 (joint fine-tuning under L_total), optionally split into phases with different
frozen groups (the Separate-* stage orders).

Steps are numbered globally from 0 across stages; step s draws its batch from
``fold_in(data_key, s)`` and its loss noise from ``fold_in(train_key, s)``, so a run that
is killed and resumed from a checkpoint repeats exactly the losses of an uninterrupted
run. Each phase starts a fresh optimiser state (its own warm-up + cosine schedule); a
checkpoint taken after step s holds the optimiser state of the phase of step s - 1.

Preemption: a SIGTERM or SIGINT during the steps finishes the current step, saves a
checkpoint, prints one line (where it stopped, how to resume) and raises
:class:`Preempted` (exit code 128 + the signal: 143 / 130); the rerun resumes there.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import warnings
from dataclasses import dataclass

import jax
import numpy as np

from recapa_jax.data.sequences import packing_for
from recapa_jax.data.windows import NegativeFn, validate_episodes
from recapa_jax.episodes import Episodes
from recapa_jax.models.recapa import Recapa, init_params
from recapa_jax.train.checkpoint import Checkpointer
from recapa_jax.train.config import TrainConfig, TrainingConfig
from recapa_jax.train.logging import MetricLogger
from recapa_jax.train.optim import lr_schedule, make_optimizer, stage_frozen
from recapa_jax.train.sharding import (
    barrier,
    check_divisible,
    make_mesh,
    replicate,
    replicated,
)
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
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.int32(bool(caught)))))


@dataclass
class TrainResult:
    state: TrainState
    history: list  # [(step, {metric: float})]
    model: Recapa
    config: TrainingConfig
    stopped_early: bool
    trace_counts: dict  # {"phase i train/sample": traces}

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
) -> TrainResult:
    """Train ReCAPA on ``episodes``.

    Args:
      cfg: the training config (model, loss, train sections); an
        :class:`~recapa_jax.config.ExperimentConfig` passes ``cfg.training()``.
      episodes: demonstrations (every process passes the same ones).
      neg_fn: hard-negative generator ``(key, actions [B, W], valid [B, W], N) ->
        (neg [B, N, W], kind [B, N])``; None = no hard negatives (in-batch only).
      workdir: checkpoints go to ``workdir/checkpoints``, TensorBoard events to
        ``workdir/tb``; the newest intact checkpoint there is resumed (after checking its
        config: a mismatch raises CheckpointMismatchError); corrupt newer ones are skipped
        with a warning line and moved aside (see :mod:`recapa_jax.train.checkpoint`).
      mesh: a 1-D ``data`` mesh (default: every device).
      stop_after: stop (as if killed, no final checkpoint) before running this step.
      model: a :class:`Recapa` with a custom text encoder (default ``Recapa(cfg.model)``).
      initial_params: start from these parameters instead of a fresh initialisation
        (fine-tuning a trained model, e.g. on its own on-policy data).
    """
    cfg = as_training_config(cfg)
    tc = cfg.train
    validate_episodes(episodes, cfg.model)
    mesh = make_mesh() if mesh is None else mesh
    check_divisible(tc.batch_size, mesh)
    model = Recapa(cfg.model) if model is None else model
    if model.config != cfg.model:
        raise ValueError("the model's config differs from cfg.model")
    keys = run_keys(tc.seed)
    phases = build_phases(tc)
    rep = replicated(mesh)
    if initial_params is None:
        params = jax.jit(lambda: init_params(keys["init"], model), out_shardings=rep)()
    else:
        params = replicate(initial_params, mesh)
    episodes_dev = replicate(episodes, mesh)
    packing = None if cfg.model.memory == "none" else packing_for(episodes, tc.seed)

    ckpt = None
    start, state = 0, None
    if workdir is not None:
        barrier("recapa_checkpointer")  # orbax's first collective: every process present
        ckpt = Checkpointer(
            os.path.join(workdir, "checkpoints"), cfg.to_dict(), tc.checkpoint_every, tc.keep
        )
        # the newest intact checkpoint (a corrupt newer one is skipped with a warning and
        # moved aside: this run saves that step again); a config mismatch raises
        single = jax.process_count() == 1
        found = ckpt.restore_latest(
            lambda step: _target_state(tc, phases, params, keys, step, mesh),
            move_aside_corrupt=single,
        )
        if found is not None:
            start, state = found.step, found.state
            if found.skipped and not single:
                barrier(f"recapa_checkpoint_restored_{start}")
                if jax.process_index() == 0:
                    ckpt.move_aside(found.skipped)
                barrier(f"recapa_checkpoint_moved_{start}")
                ckpt.manager.reload()
    # TensorBoard events from process 0 only (the others write nothing of their own)
    log_dir = os.path.join(workdir, "tb") if workdir and jax.process_index() == 0 else None
    logger = MetricLogger(log_dir, phases[-1].end, start, tc.progress)
    trace_counts, stopped, last_saved, done, preempted = {}, False, start, start, False
    with warnings.catch_warnings(), _catch_stop_signals() as caught:
        # CPU cannot always reuse donated buffers; that is harmless.
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        for ph in phases:
            if ph.end <= start:
                continue
            frozen = stage_frozen(ph.stage, ph.frozen, params)
            opt = make_optimizer(tc, ph.steps, frozen, params)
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
            schedule = lr_schedule(tc, ph.steps)
            # Compile ahead (one trace each), then line the processes up before the first
            # step: the first cross-process collective must not wait on a slower compile.
            sample_low = sample_fn.lower(episodes_dev, state.step)
            sample_c = sample_low.compile()
            train_c = train_fn.lower(state, sample_low.out_info).compile()
            barrier(f"recapa_train_phase_{ph.index}_compiled_{start}")
            for s in range(max(start, ph.start), ph.end):
                if stop_after is not None and s >= stop_after:
                    stopped = True
                    break
                batch = sample_c(episodes_dev, state.step)
                state, metrics = train_c(state, batch)
                logger.record(s, metrics)
                done = s + 1
                if done % tc.log_every == 0:
                    logger.flush(
                        {"train/lr": float(schedule(s - ph.start)), "train/stage": ph.stage}
                    )
                preempted = _stop_requested(caught, done, tc.log_every)
                if ckpt is not None and (preempted or ckpt.should_save(done)):
                    logger.flush()
                    ckpt.save(done, state, {"phase": ph.index})
                    last_saved = done
                if preempted:
                    break
            trace_counts[f"phase {ph.index} train"] = train_fn.trace_count()
            trace_counts[f"phase {ph.index} sample"] = sample_fn.trace_count()
            if stopped or preempted:
                break
    logger.flush()
    preempted = preempted or _stop_requested(caught, 0, 1)  # caught after the last step
    if ckpt is not None:
        final = int(np.asarray(jax.device_get(state.step.addressable_data(0))))
        if not stopped and final != last_saved:
            ckpt.save(final, state, {"phase": phases[-1].index})
        ckpt.close()
    logger.close()
    if preempted:
        sig = caught[0] if caught else signal.SIGTERM
        where = "no checkpoint (no workdir): the steps are lost"
        if ckpt is not None:
            where = f"checkpoint in {ckpt.directory}; rerun the same command to resume"
        if jax.process_index() == 0:
            print(
                f"stopped by {signal.Signals(sig).name} after step {done} of "
                f"{phases[-1].end}: {where}",
                file=sys.stderr,
                flush=True,
            )
        raise Preempted(128 + sig)
    return TrainResult(state, logger.history, model, cfg, stopped, trace_counts)


def _fresh_state(params, opt, train_key, step: int, mesh) -> TrainState:
    rep = replicated(mesh)
    opt_state = jax.jit(opt.init, out_shardings=rep)(params)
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
) -> TrainState:
    """Restore the TrainState saved under ``workdir/checkpoints``, checking config, tree,
    shapes and fingerprint: the newest intact step when ``step`` is None (a corrupt newer
    one is skipped with a warning line), else exactly ``step``. Raises CheckpointError
    (CheckpointMismatchError / CheckpointCorruptError). Writes nothing."""
    from recapa_jax.train.checkpoint import CheckpointError

    cfg = as_training_config(cfg)
    mesh = make_mesh() if mesh is None else mesh
    model = Recapa(cfg.model) if model is None else model
    tc = cfg.train
    directory = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint under {os.path.abspath(directory)}")
    ckpt = Checkpointer(directory, cfg.to_dict(), 0, tc.keep, create=False)
    cache = {}

    def make_target(s: int) -> TrainState:  # params built only once a config matched
        if "params" not in cache:
            keys = run_keys(tc.seed)
            init = jax.jit(lambda: init_params(keys["init"], model), out_shardings=replicated(mesh))
            cache["params"], cache["keys"] = init(), keys
        return _target_state(tc, build_phases(tc), cache["params"], cache["keys"], s, mesh)

    try:
        if step is None:
            found = ckpt.restore_latest(make_target, min_step=0)
            if found is None:
                raise CheckpointError(f"no checkpoint under {ckpt.directory}")
            return found.state
        if step not in ckpt.all_steps():
            have = ", ".join(map(str, ckpt.all_steps())) or "none"
            raise CheckpointError(
                f"no checkpoint step {step} under {ckpt.directory} (steps: {have})"
            )
        ckpt.check_config(ckpt.read_meta(step), step)  # before building anything
        state, _ = ckpt.restore(step, make_target(step))
    finally:
        ckpt.close()
    return state
