"""Baselines run on the household suite (brax PPO), and the brax compatibility shim.

``recapa_jax.baselines.ppo`` imports brax's trainer lazily; importing this
package does not install anything into ``jax``.
"""

from recapa_jax.baselines import brax_compat

__all__ = ["brax_compat"]
