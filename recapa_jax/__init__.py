"""recapa-jax: ReCAPA (hierarchical predictive correction against cascading
failures in long-horizon embodied agents) in JAX/Flax.

Sub-packages, by role:

- ``envs``      MJX household task suite (scene, tasks, planner, oracle).
- ``data``      expert demonstrations, sliding windows, hard negatives.
- ``models``    Flax modules: encoders, cross-level predictors, score field, action head.
- ``losses``    InfoNCE, denoising score matching, Sinkhorn divergence, BC.
- ``train``     jitted data-parallel train step, checkpoints, logging.
- ``inference`` three-tier inference correction and the vectorised rollout.
- ``metrics``   EPR / PAC error-propagation metrics (standalone, NumPy).
"""

__version__ = "0.1.0"
