"""Configs shared by the training tests (imported by conftest.py and the test modules)."""

from recapa_jax.data.synthetic import SyntheticConfig, model_config_for
from recapa_jax.train import get_config

SC = SyntheticConfig()


def default_cfg(*overrides: str):
    """The default preset on the synthetic data (checkpoints every 50 steps, no bar)."""
    cfg = get_config("default", ["train.progress=false", "train.checkpoint_every=50", *overrides])
    return cfg.replace(model=model_config_for(SC, cfg.model))
