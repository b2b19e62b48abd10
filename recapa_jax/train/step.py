"""The jitted train step (state donated, data-parallel over the ``data`` mesh axis) and
the jitted batch sampler. Both count their traces: a second trace (a recompile within a
run, e.g. from a shape or dtype change) raises :class:`RetraceError`."""

from __future__ import annotations

import chex
import jax
import optax

from recapa_jax.data.sequences import row_schedule, sample_row_anchors, sequence_batch
from recapa_jax.data.windows import NegativeFn, batch_from_anchors, make_batch
from recapa_jax.episodes import Episodes
from recapa_jax.losses.total import LossConfig, total_loss
from recapa_jax.models.config import ModelConfig
from recapa_jax.tracing import count_traces
from recapa_jax.train.sharding import data_sharded, replicated
from recapa_jax.train.state import TrainState


def train_step(
    state: TrainState,
    batch,
    *,
    model,
    loss_cfg: LossConfig,
    optimizer: optax.GradientTransformation,
    stage: int,
):
    """One optimisation step (pure). Loss noise uses ``fold_in(state.key, state.step)``.

    Returns (new state, metrics {name: scalar}: ``loss``, every unweighted term,
    accuracies, ``grad_norm``).
    """
    key = jax.random.fold_in(state.key, state.step)
    grad_fn = jax.value_and_grad(total_loss, has_aux=True)
    (_, metrics), grads = grad_fn(state.params, model, loss_cfg, batch, key, stage)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = dict(metrics, grad_norm=optax.tree.norm(grads))
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def make_train_step(
    model,
    loss_cfg: LossConfig,
    optimizer: optax.GradientTransformation,
    stage: int,
    mesh=None,
    *,
    chex_max_traces: int | None = None,
):
    """``jit(train_step)`` with the state donated. With a mesh: state replicated, batch
    split over ``data``, metrics replicated. ``fn(state, batch) -> (state, metrics)``.

    ``chex_max_traces`` additionally wraps the step in ``chex.assert_max_traces`` (whose
    counter is global per call site: clear it with ``chex.clear_trace_counter()``)."""

    def fn(state, batch):
        return train_step(
            state, batch, model=model, loss_cfg=loss_cfg, optimizer=optimizer, stage=stage
        )

    fn = counted = count_traces(fn, 1, f"train_step(stage {stage})")
    if chex_max_traces is not None:
        fn = chex.assert_max_traces(fn, n=chex_max_traces)
    shardings = {}
    if mesh is not None:
        rep = replicated(mesh)
        shardings = dict(in_shardings=(rep, data_sharded(mesh)), out_shardings=(rep, rep))
    jitted = jax.jit(fn, donate_argnums=(0,), **shardings)
    jitted.trace_count = counted.trace_count
    return jitted


def make_sample_fn(
    model_cfg: ModelConfig,
    batch_size: int,
    num_negatives: int,
    neg_fn: NegativeFn | None,
    data_key: jax.Array,
    with_positive: bool,
    mesh=None,
    *,
    boundary_weight: float = 0.0,
    packing=None,
    sequence_rows: int = 0,
):
    """``jit(sample)``: ``fn(episodes, step) -> Batch`` with anchors, hard negatives and
    positives drawn from ``fold_in(data_key, step)``; the batch comes out split over the
    ``data`` axis when a mesh is given (episodes and step replicated). With a ``packing``
    (:func:`recapa_jax.data.sequences.pack_episodes`) the batch also holds
    ``sequence_rows`` rows of whole episodes (an epoch = every row once) and the anchors
    are drawn among their steps."""

    row_key = jax.random.fold_in(data_key, 0x7FFFFFFF)  # the epochs' row orders
    if packing is not None:  # a data set smaller than one step's rows: all of them
        sequence_rows = min(sequence_rows, packing.ep.shape[0])

    def sample(episodes: Episodes, step):
        key = jax.random.fold_in(data_key, step)
        if packing is not None:  # episode memory: anchors among whole packed episodes
            k_anchor, k_rest = jax.random.split(key)
            rows = row_schedule(row_key, step, packing.ep.shape[0], sequence_rows)
            seq = sequence_batch(episodes, packing, rows)
            ep, t, pos = sample_row_anchors(
                k_anchor, seq, packing, rows, batch_size, boundary_weight
            )
            b = batch_from_anchors(
                k_rest, episodes, ep, t, model_cfg, num_negatives, neg_fn, with_positive
            )
            return b.replace(sequence=seq, seq_pos=pos)
        return make_batch(
            key,
            episodes,
            model_cfg,
            batch_size,
            num_negatives,
            neg_fn,
            with_positive,
            boundary_weight,
        )

    fn = count_traces(sample, 1, "sample_batch")
    shardings = {}
    if mesh is not None:
        rep = replicated(mesh)
        shardings = dict(in_shardings=(rep, rep), out_shardings=data_sharded(mesh))
    jitted = jax.jit(fn, **shardings)
    jitted.trace_count = fn.trace_count
    return jitted
