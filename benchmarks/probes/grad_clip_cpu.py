"""CPU mechanism check of PPO's gradient clip on the baseline (issue 10), on a forked state.

    python benchmarks/probes/grad_clip_cpu.py [--num-envs 256] [--iterations 3] [--out FILE.json]

Why: on the same CAM env brax's PPO (no gradient clip) reached NSD 43.5% on line after 9.83M
env steps where our `gpu` preset's baseline reached 1.2% (`benchmarks/results/issue13_h100/`),
and our global-norm clip of 0.5 is taken over actor and critic together.

A baseline trainer with the `gpu` preset's minibatch (``--num-envs`` / 2 minibatches: 128 envs x
100 steps = 12,800 transitions at the default, the `gpu` preset's 4096 / 32) and network trains
``--iterations`` iterations on stage 1 (line). That state is forked: from the same state and key,
one more iteration runs per clip setting. The rollout is the same in every fork; they differ only
in how the PPO steps are clipped. Per setting:
  * ``grad_norm_policy`` / ``grad_norm_value``: the minibatch gradient norms (before the clip),
    means over the iteration's minibatch steps;
  * ``clip_scale_policy``: the factor the clip multiplies the actor's gradient by (1 = none);
  * ``kl_update``: KL(pi_before || pi_after) of the fork's update: how far PPO moved the actor.
KLs are means over the rollout's observations (diagonal Gaussians, normalised observations).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import (cpu_probe_args, fork_after_warmup, gpu_preset_at, two_maze_curriculum,  # noqa: E402
                                print_table, write_probe)
from cdan_jax.agent.networks import gaussian_kl
from cdan_jax.config import apply_preset
from cdan_jax.algo.trainer import Trainer

# (name, grad_clip_scope, max_grad_norm): the default, the clip per network, a 10x looser
# global clip, and (in effect) none, as brax's PPO
SETTINGS = (("global 0.5 (default)", "global", 0.5), ("per_network 0.5", "per_network", 0.5),
            ("global 5", "global", 5.0), ("none (1e9)", "global", 1e9))


def config(num_envs: int, iterations: int, curriculum: Path, scope: str, clip: float, per_call: int):
    return gpu_preset_at(num_envs, curriculum=str(curriculum),
                         stage_steps=num_envs * apply_preset("gpu").unroll_length * (iterations + 1),
                         grad_clip_scope=scope, max_grad_norm=clip, iterations_per_call=per_call)


def main(argv=None):
    a = cpu_probe_args(__doc__, argv, num_envs=256)
    cur = two_maze_curriculum()

    warm = Trainer(config(a.num_envs, a.iterations, cur, "global", 0.5, a.iterations))
    fork, obs, pi_before, _, m_warm = fork_after_warmup(warm, 0)  # stage 1: line
    net = warm.networks

    rows = []
    for name, scope, clip in SETTINGS:
        tr = Trainer(config(a.num_envs, a.iterations, cur, scope, clip, 1))
        ts_c, m = tr.run_chunk(jax.tree.map(jnp.array, fork), tr.stage_data(0, stage_iteration=a.iterations))
        p_c = jax.tree.map(lambda x: x[0], ts_c.params["policy"])
        row = {"setting": name, "grad_clip_scope": scope, "max_grad_norm": clip,
               **{k: float(jnp.mean(m[f"ppo/{k}"])) for k in
                  ("grad_norm_policy", "grad_norm_value", "grad_norm_total", "clip_scale_policy")},
               "kl_update": float(jnp.mean(gaussian_kl(pi_before, net.policy_apply(p_c, obs)))),
               "reward_per_step": float(jnp.mean(m["env/reward_per_step"]))}
        rows.append(row)
        print(json.dumps(row), flush=True)

    write_probe(a, "grad_clip_cpu.py", rows, minibatch_transitions=a.num_envs // 2 * warm.config.unroll_length,
                warm_clip_scale_policy=[float(x) for x in jnp.ravel(m_warm["ppo/clip_scale_policy"])])
    print_table(rows, [("setting", ">22s", "setting"), ("|g_pi|", "8.3f", "grad_norm_policy"),
                       ("|g_v|", "8.3f", "grad_norm_value"), ("scale_pi", "9.4f", "clip_scale_policy"),
                       ("KL(update)", "11.2e", "kl_update")])


if __name__ == "__main__":
    main()
