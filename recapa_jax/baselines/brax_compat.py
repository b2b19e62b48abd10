"""Compatibility shim: ``jax.device_put_replicated`` for brax's trainers.

Why this exists: brax 0.14.2's ``brax.training.agents.ppo.train`` (and
``brax.training.pmap.bcast_local_devices``) call ``jax.device_put_replicated``,
which JAX 0.10 removed (google/brax issue 671, open). Pinning JAX below 0.10 is
not an option (the GPU image ships 0.11), so we provide the drop-in replacement
JAX documents (docs.jax.dev/en/latest/migrate_pmap.html): stack the value along a
new leading axis of size ``len(devices)`` and ``jax.device_put`` it with a
``NamedSharding`` over a 1-D mesh of those devices, one slice per device. That is
the layout ``jax.pmap`` consumes and brax's ``_unpmap`` reads back
(``addressable_shards[0].data.squeeze(0)``).

Use it only around brax training calls::

    with brax_compat.replicated_device_put():
        ppo.train(...)

or call :func:`install` once (idempotent; a no-op where JAX still has the function).
Delete this module once brax stops calling the removed function.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["device_put_replicated", "install", "installed", "replicated_device_put", "uninstall"]

# brax's pmap axis name. On one device, the shards of a pmap's outputs carry the
# pmap's mesh in their type, and so do values computed from them. Placing the
# replicated state the same way (a jitted placement over a mesh axis named like
# brax's) makes brax's evaluator, jitted on ``_unpmap``-ed params, see the same
# input types from its second call on: it compiles twice per training run rather
# than three times (measured; the first call's env state from a plain reset
# still differs).
_AXIS = "i"


def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """Replicate a pytree over ``devices`` (JAX's removed function): every leaf [...] ->
    [D, ...], equal in every slice, sharded along the leading axis with slice i on
    ``devices[i]``."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs a non-empty sequence of devices, got []")
    n = len(devices)
    sharding = NamedSharding(Mesh(np.array(devices), (_AXIS,)), PartitionSpec(_AXIS))

    # Stack and place in one jitted call: the same placement as
    # ``jax.device_put(stacked, sharding)`` (the documented replacement), but the
    # per-device shards come out typed exactly like a pmap's outputs (see _AXIS).
    def stack(tree):
        return jax.tree.map(lambda leaf: jax.numpy.broadcast_to(leaf[None], (n, *leaf.shape)), tree)

    leaves, treedef = jax.tree.flatten(x)
    leaves = [jax.numpy.asarray(leaf) for leaf in leaves]
    out = jax.jit(stack, out_shardings=sharding)(leaves)
    return jax.tree.unflatten(treedef, out)


_installed_by_us = False


def installed() -> bool:
    """Whether ``jax.device_put_replicated`` resolves (ours or JAX's own)."""
    return hasattr(jax, "device_put_replicated")  # jax's __getattr__ raises AttributeError


def install() -> bool:
    """Make ``jax.device_put_replicated`` available (idempotent): True if this call
    installed the shim, False if something already provides it."""
    global _installed_by_us
    if installed():
        return False
    jax.device_put_replicated = device_put_replicated
    _installed_by_us = True
    return True


def uninstall() -> None:
    """Remove the shim if this module installed it (JAX's own function is left alone)."""
    global _installed_by_us
    if _installed_by_us and vars(jax).get("device_put_replicated") is device_put_replicated:
        del jax.device_put_replicated
    _installed_by_us = False


@contextlib.contextmanager
def replicated_device_put() -> Iterator[None]:
    """Context manager: the shim is installed inside the block, removed after (if ours)."""
    added = install()
    try:
        yield
    finally:
        if added:
            uninstall()
