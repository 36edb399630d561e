"""CPU mechanism check of the inputs that first vary at a later stage: the context's one-hot and
the torso's x-y under the running observation statistics (issue 10), normalised against raw.

    python benchmarks/probes/input_normalization_cpu.py [--num-envs 256] [--iterations 3] [--out FILE.json]

Why: brax's running statistics put a maze's one-hot entry at 1e6 until its stage and at 10-46
standard units early in it (`context_normalization_cpu.py`). The torso's y after `line` (a
corridor along x) has the same shape. Such an input can saturate the first layer (no gradient
through those units) or, once the units are not saturated, it can dominate the policy's gradient
through its first-layer weights, and with the global-norm clip it can shrink the step of every
other weight.

Per setting, one seed, the `gpu` preset at ``--num-envs`` envs on line + corner1: ``--iterations``
iterations of stage 1, then 12 of stage 2, each its own call. Per stage-2 iteration, from the
trainer's metrics: the largest |input| of the context and position parts and their share beyond 5,
the PPO actor's gradient norm before the clip, the clip's factor on it and PPO's KL. After the 12th,
on a fresh rollout (corner1's envs only): the share of the actor's first-layer units with
|pre-activation| > 3 (tanh' < 0.01), and the share of the surrogate's gradient norm that sits on
the first-layer weights of the context and position inputs.

Caveat: a CPU warm-up of a few iterations does not walk down `line`, so the y it has seen is a
standing ant's sway, and corner1's envs in 12 iterations do not climb far. The magnitudes are a
lower bound of what a GPU run at 20M steps per stage shows; its metrics log the same `input/*`.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import (cpu_probe_args, gpu_preset_at, ppo_term_grads, print_table,  # noqa: E402
                                two_maze_curriculum, write_probe)
from cdan_jax.algo.trainer import Trainer  # noqa: E402

SETTINGS = (("normalised (the default before 2026-12-24)", dict(normalize_context=True, normalize_position=True)),
            ("context + position raw", dict(normalize_context=False, normalize_position=False)))
STAGE2_ITERATIONS = 12
METRICS = ("input/context_abs_max", "input/context_over_5", "input/position_abs_max", "input/position_over_5",
           "ppo/grad_norm_policy", "ppo/clip_scale_policy", "ppo/approx_kl")


def first_layer_checks(tr: Trainer, ts1, seed: int = 7) -> dict:
    """On a fresh rollout of ``ts1`` (one seed's state): corner1's envs' first-layer saturation and the
    surrogate gradient's share on the first-layer rows of each part."""
    _, trj = jax.jit(tr.rollout)(ts1, ts1.env_state, jax.random.PRNGKey(seed))
    hot = np.asarray(trj.obs[..., tr.env.observation_parts()["context"][0] + 1]) > 0.5  # [T, B] corner1's entry
    new_maze = hot.all(0)  # [B] envs in corner1 for the whole rollout
    obs_n = tr._normalize(ts1.obs_stats, trj.obs)[:, new_maze]  # [T, B_new, O]
    trunk = ts1.params["policy"]["params"]["trunk"]["hidden_0"]
    pre = obs_n @ trunk["kernel"] + trunk["bias"]
    grads, _ = ppo_term_grads(tr, ts1, jax.tree.map(lambda x: x[:, new_maze], trj))
    g = grads["policy"]["policy"]
    total = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(g))))
    g_kernel = g["params"]["trunk"]["hidden_0"]["kernel"]  # [O, H]
    out = {"new_maze_envs": int(new_maze.sum()), "saturated_units": float(jnp.mean(jnp.abs(pre) > 3.0)),
           "policy_grad_norm": total}
    inputs = tr._input_metrics(obs_n)  # the trainer's own per-part metrics, on corner1's envs
    for part, (lo, hi) in tr.env.observation_parts().items():
        out[f"grad_share_{part}"] = float(jnp.linalg.norm(g_kernel[lo:hi]) / total)
        out[f"input_abs_max_{part}"] = float(inputs[f"input/{part}_abs_max"])
    return out


def main(argv=None):
    a = cpu_probe_args(__doc__, argv, num_envs=256)
    cur = two_maze_curriculum()
    rows, per_iteration = [], {}
    unroll = gpu_preset_at(a.num_envs).unroll_length
    for name, overrides in SETTINGS:
        tr = Trainer(gpu_preset_at(a.num_envs, curriculum=str(cur), iterations_per_call=1,
                                   stage_steps=a.num_envs * unroll * max(a.iterations, STAGE2_ITERATIONS),
                                   seeds=(0,), **overrides))
        ts = tr.init()
        for i in range(a.iterations):
            ts, _ = tr.run_chunk(ts, tr.stage_data(0, stage_iteration=i))
        trace = []
        for i in range(STAGE2_ITERATIONS):
            ts, m = tr.run_chunk(ts, tr.stage_data(1, stage_iteration=i))
            trace.append({"iteration": i + 1, **{k: float(jnp.mean(m[k])) for k in METRICS}})
        per_iteration[name] = trace
        ts1 = jax.tree.map(lambda x: x[0], jax.device_get(ts))
        row = {"setting": name, **overrides, **first_layer_checks(tr, ts1),
               "stage2_first": trace[0], "stage2_last": trace[-1]}
        rows.append(row)
        print(json.dumps(row), flush=True)
        for t in trace:
            print(name, json.dumps(t), flush=True)

    write_probe(a, "input_normalization_cpu.py", rows, stage2_iterations=STAGE2_ITERATIONS,
                per_iteration=per_iteration)
    print_table(rows, [("setting", ">24s", "setting"), ("saturated", "10.4f", "saturated_units"),
                       ("|g_pi|", "9.3f", "policy_grad_norm"), ("g ctx", "7.3f", "grad_share_context"),
                       ("g pos", "7.3f", "grad_share_position"), ("g prop", "7.3f", "grad_share_proprio")])


if __name__ == "__main__":
    main()
