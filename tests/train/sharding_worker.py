"""Subprocess worker of test_train_sharding.py (XLA_FLAGS and jax.distributed must be set
up before JAX starts, so these runs cannot share the test process).

    python sharding_worker.py devices                       # 1-device and all-device runs
    python sharding_worker.py multiprocess ADDR N PROC_ID   # one process of N

Prints one line ``RESULT {json}`` (process 0) with the per-step metrics of each run.
"""

import json
import sys

from recapa_jax.train.sharding import initialize_distributed

if sys.argv[1] == "multiprocess":
    initialize_distributed(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))

import jax  # noqa: E402

from recapa_jax.data.synthetic import (  # noqa: E402
    SyntheticConfig,
    make_synthetic_episodes,
    model_config_for,
    simple_hard_negatives,
)
from recapa_jax.models import ModelConfig  # noqa: E402
from recapa_jax.train import TrainConfig, TrainingConfig, make_mesh, train  # noqa: E402

SC = SyntheticConfig()
TINY = ModelConfig(
    d_model=16,
    num_heads=2,
    head_hidden=32,
    score_hidden=32,
    action_window=3,
    subgoal_window=6,
    subgoal_stride=2,
    trajectory_window=12,
)
CFG = TrainingConfig(
    model=model_config_for(SC, TINY),
    train=TrainConfig(
        batch_size=8,
        num_negatives=2,
        stage1_steps=0,
        stage2_steps=3,
        warmup_steps=1,
        log_every=1,
        progress=False,
    ),
)


def run(mesh):
    episodes = make_synthetic_episodes(16, SC, seed=3)
    result = train(CFG, episodes, neg_fn=simple_hard_negatives(SC.num_actions), mesh=mesh)
    return [m for _, m in result.history]


if sys.argv[1] == "devices":
    out = {
        "num_devices": len(jax.devices()),
        "one": run(make_mesh(jax.devices()[:1])),
        "all": run(make_mesh()),
    }
else:
    out = {
        "num_devices": len(jax.devices()),
        "processes": jax.process_count(),
        "multi": run(make_mesh()),
    }
    # A host-side pipeline: every process holds its rows of the global batch and they are
    # assembled with jax.make_array_from_process_local_data.
    import jax.numpy as jnp  # noqa: E402
    import numpy as np  # noqa: E402

    from recapa_jax.data.windows import make_batch  # noqa: E402
    from recapa_jax.train.sharding import (  # noqa: E402
        host_local_to_global,
        process_rows,
        replicated,
    )

    episodes = make_synthetic_episodes(16, SC, seed=3)
    local_dev = jax.local_devices()[0]
    sample = jax.jit(
        lambda e: make_batch(
            jax.random.PRNGKey(9), e, CFG.model, 8, 2, simple_hard_negatives(SC.num_actions)
        )
    )
    host = jax.device_get(sample(jax.device_put(episodes, local_dev)))  # the same everywhere
    rows = process_rows(8)
    mesh = make_mesh()
    glob = host_local_to_global(jax.tree.map(lambda x: x[rows], host), mesh, 8)
    sums = jax.jit(
        lambda b: (jnp.sum(b.action.obs), jnp.sum(b.label * (1 + jnp.arange(8)))),
        out_shardings=replicated(mesh),
    )(glob)
    want = (float(np.sum(host.action.obs)), float(np.sum(host.label * (1 + np.arange(8)))))
    out["host_batch"] = [float(np.asarray(x.addressable_data(0))) for x in sums]
    out["host_batch_expected"] = want
if jax.process_index() == 0:
    print("RESULT " + json.dumps(out), flush=True)
