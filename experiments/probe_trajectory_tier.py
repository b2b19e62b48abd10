"""Does the trajectory tier's score rank candidate actions? A probe of a finished
``experiments.train_mjx`` run.

    python -m experiments.probe_trajectory_tier                      # results/train_mjx_default
    python -m experiments.probe_trajectory_tier --run DIR --anchors 512 --json OUT.json

On held-out expert steps of the run (the last tenth of its demonstrations, as in the
main job), the action head's top-K candidates are each appended to the step's
trajectory window and scored as the trajectory tier scores them at inference,
``-SinkhornDivergence(trajectory tokens, prompt tokens)``. Reported: how often the
score's argmax is the expert action when the expert action is among the K (chance is
1/K), the expert's mean rank, how often the argmax is the policy's top-1, and the
spread of the scores over the K candidates against their spread across steps. A
score that ranks candidates puts the expert first far above chance; one that only
measures the trajectory as a whole has a candidate spread far below the across-step
spread.

The trained parameters come from the run's final checkpoint (``train`` resumes at the
last step and returns without training).
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.probe_trajectory_tier",
        description="Measure whether the trajectory tier's Sinkhorn score ranks the "
        "candidate actions of held-out expert steps (a finished train_mjx run).",
    )
    p.add_argument(
        "--run",
        default=os.path.join("results", "train_mjx_default"),
        help="results folder of experiments.train_mjx (with checkpoints/)",
    )
    p.add_argument("--anchors", type=int, default=512, help="held-out steps to probe")
    p.add_argument(
        "--json",
        default=None,
        help="write the result here (default RUN/probe_trajectory_tier.json)",
    )
    return p.parse_args(argv)


def probe(params, model, episodes, correction, anchors: int, seed: int = 0) -> dict:
    """Candidate ranking of the trajectory score on ``anchors`` steps of ``episodes``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from recapa_jax.data.windows import all_anchors, batch_from_anchors
    from recapa_jax.losses.sinkhorn import sinkhorn_divergence
    from recapa_jax.models import recapa as rm

    m = rm.as_model(model)
    k = correction.top_k
    ep, t = all_anchors(episodes)
    pick = np.random.default_rng(seed).choice(len(ep), min(anchors, len(ep)), replace=False)
    ep, t = jnp.asarray(ep[pick]), jnp.asarray(t[pick])

    @jax.jit
    def run(params, episodes, ep, t):
        b = batch_from_anchors(jax.random.PRNGKey(0), episodes, ep, t, m.config, 0, None)
        rows = jnp.arange(ep.shape[0])
        goal = b.subgoal_tokens[rows, b.subgoal_index]
        logits = rm.action_logits(params, m, b.action, b.prompt_tokens, goal)
        top = jnp.argsort(-logits, -1)[:, :k]  # [B, K] the policy's candidates
        nu, nu_w = rm.prompt_tokens(params, m, b.prompt_tokens)

        def scores(window, cands, nu, nu_w):  # one step: [K] trajectory scores
            def one(a):  # the window ends at t, so a_t is its last action
                w = window.replace(actions=window.actions.at[-1].set(a))
                mu, mu_w = rm.trajectory_tokens(params, m, w)
                return -sinkhorn_divergence(
                    mu,
                    nu,
                    mu_w,
                    nu_w,
                    epsilon=correction.sinkhorn_epsilon,
                    num_iters=correction.sinkhorn_iters,
                )

            return jax.vmap(one)(cands)

        return jax.vmap(scores)(b.trajectory, top, nu, nu_w), top, b.label

    sc, top, label = (np.asarray(x) for x in run(params, episodes, ep, t))
    inside = (top == label[:, None]).any(-1)
    expert = np.argmax(top == label[:, None], -1)
    best = sc.argmax(-1)
    rank = np.argsort(np.argsort(-sc, -1), -1)[np.arange(len(sc)), expert]
    spread = sc.max(-1) - sc.min(-1)

    def mean_or_none(x):  # None when the expert is never among the K
        return float(x.mean()) if x.size else None

    return {
        "anchors": int(len(sc)),
        "top_k": k,
        "expert_in_top_k": float(inside.mean()),
        "top1_is_expert": float((top[:, 0] == label).mean()),
        "argmax_is_expert_when_in_top_k": mean_or_none(best[inside] == expert[inside]),
        "chance": 1.0 / k,
        "expert_mean_rank_0_based": mean_or_none(rank[inside]),
        "chance_mean_rank": (k - 1) / 2.0,
        "argmax_is_top1": float((best == 0).mean()),
        "mean_score": float(sc.mean()),
        "std_of_step_mean_score": float(sc.mean(-1).std()),
        "mean_candidate_spread": float(spread.mean()),
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    cfg_path = os.path.join(args.run, "config.json")
    if not os.path.exists(cfg_path):
        print(
            f"error: {cfg_path} not found: run python -m experiments.train_mjx first",
            file=sys.stderr,
        )
        return 2
    if args.anchors < 1:
        print(f"error: --anchors must be >= 1, got {args.anchors}", file=sys.stderr)
        return 2
    import dataclasses

    import jax

    from experiments.train_mjx import held_out_split
    from recapa_jax.data import demos as demos_lib
    from recapa_jax.data.negatives import make_hard_negatives
    from recapa_jax.inference import CorrectionConfig
    from recapa_jax.train.config import ExperimentConfig
    from recapa_jax.train.loop import train

    with open(cfg_path) as f:
        saved = json.load(f)
    cfg = ExperimentConfig.from_dict(saved["experiment"])
    cfg = cfg.replace(train=dataclasses.replace(cfg.train, progress=False))
    cc = CorrectionConfig(**saved["correction"])
    eps, _ = demos_lib.load_demos(os.path.join(args.run, "demos.npz"))
    train_eps, held = held_out_split(eps, int(saved["demos"]))
    held = jax.tree.map(jax.numpy.asarray, held)
    result = train(cfg, train_eps, neg_fn=make_hard_negatives, workdir=args.run)
    out = probe(result.params, result.model, held, cc, args.anchors, seed=int(saved["seed"]))
    text = json.dumps(out, indent=2)
    print(text)
    path = args.json or os.path.join(args.run, "probe_trajectory_tier.json")
    with open(path, "w") as f:
        f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
