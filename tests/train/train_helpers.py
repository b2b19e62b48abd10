"""Configs shared by the training tests (imported by conftest.py and the test modules)."""

from recapa_jax.config import apply_overrides
from recapa_jax.data.synthetic import SyntheticConfig, model_config_for
from recapa_jax.train import TrainingConfig

SC = SyntheticConfig()


def default_cfg(*overrides: str):
    """The library's default training config on the synthetic data (checkpoints every 50
    steps, no bar)."""
    cfg = apply_overrides(
        TrainingConfig(),
        ["train.progress=false", "train.checkpoint_every=50", *overrides],
        allow_derived=True,
    )
    return cfg.replace(model=model_config_for(SC, cfg.model))
