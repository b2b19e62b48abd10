"""Subprocess worker of test_loop_preemption.py, and its shared pieces: one phase (one
train program) of a tiny model on synthetic data, no periodic checkpoints.

    python preempt_worker.py WORKDIR STEP   # sends itself SIGTERM during step STEP
"""

import os
import sys

from recapa_jax.data.synthetic import (
    SyntheticConfig,
    make_synthetic_episodes,
    model_config_for,
    simple_hard_negatives,
)
from recapa_jax.models import ModelConfig
from recapa_jax.train import TrainConfig, TrainingConfig, loop

SC = SyntheticConfig()
CFG = TrainingConfig(
    model=model_config_for(
        SC,
        ModelConfig(
            d_model=16,
            num_heads=2,
            head_hidden=32,
            score_hidden=32,
            action_window=3,
            subgoal_window=6,
            subgoal_stride=2,
            trajectory_window=12,
        ),
    ),
    train=TrainConfig(
        batch_size=8,
        num_negatives=2,
        stage1_steps=0,
        stage2_steps=8,
        warmup_steps=1,
        log_every=1,
        checkpoint_every=0,
        progress=False,
    ),
)


def run(workdir=None):
    episodes = make_synthetic_episodes(16, SC, seed=3)
    return loop.train(CFG, episodes, neg_fn=simple_hard_negatives(SC.num_actions), workdir=workdir)


def signal_during(step: int, signum: int):
    """Make the loop send ``signum`` to this process while it records step ``step``."""
    record = loop.MetricLogger.record

    def record_and_signal(self, s, metrics):
        record(self, s, metrics)
        if s == step:
            os.kill(os.getpid(), signum)

    loop.MetricLogger.record = record_and_signal
    return record


if __name__ == "__main__":
    import signal

    from recapa_jax import compile_cache

    compile_cache.enable()
    signal_during(int(sys.argv[2]), signal.SIGTERM)
    run(sys.argv[1])
