"""Subprocess worker of test_train_mjx.py's two-process test: ``python -m
experiments.train_mjx ARGS`` with ``mujoco.mjx.put_model`` placing the model on this
process's own device.

``mjx.put_model(m)`` without a device picks ``jax.devices()[0]``, process 0's device,
which the other processes cannot use; ``recapa_jax/envs/household.py`` should pass
``device=jax.local_devices()[0]``. Until it does, this worker does (test-only).
"""

import runpy
import sys

import jax
from mujoco import mjx

_put_model = mjx.put_model


def put_model(m, *args, device=None, **kwargs):
    return _put_model(m, *args, device=device or jax.local_devices()[0], **kwargs)


mjx.put_model = put_model
sys.argv[0] = "experiments.train_mjx"
runpy.run_module("experiments.train_mjx", run_name="__main__", alter_sys=True)
