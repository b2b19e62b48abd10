"""Shared, expensive fixtures of the training tests: one run of the default preset on the
synthetic data (its compiled programs, in the suite's persistent compilation cache, are
reused by the resume, NaN and chex tests)."""

import pytest
from train_helpers import SC, default_cfg

from recapa_jax.data.synthetic import make_synthetic_episodes, simple_hard_negatives
from recapa_jax.train import train


@pytest.fixture(scope="session")
def synthetic():
    return {
        "train": make_synthetic_episodes(256, SC, seed=1),
        "heldout": make_synthetic_episodes(64, SC, seed=2),
        "neg_fn": simple_hard_negatives(SC.num_actions),
    }


@pytest.fixture(scope="session")
def default_run(synthetic, tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("default_run"))
    result = train(default_cfg(), synthetic["train"], neg_fn=synthetic["neg_fn"], workdir=workdir)
    return result, workdir
