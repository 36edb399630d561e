"""CPU mechanism check of the diversity reward (issue 10, beyond the paper), on a forked state.

    python benchmarks/probes/diversity_reward_cpu.py [--num-envs 64] [--iterations 3] [--out FILE.json]

A ``de`` trainer (the smoke preset widened to 64x64 tanh, 100-step unrolls) trains
``--iterations`` iterations on stage 2 (line + corner1). That state is then forked: from the
same state and key, one more iteration runs for each weight ``w`` of ``--diversity-reward``
(0, 0.03, 0.1, 0.3). The rollout is the same in every fork (the reward enters after it), so the
forks differ only by the intrinsic reward in GAE. Per weight:
  * ``reward/diversity``: the mean intrinsic reward per step (before the weight), beside the
    mean extrinsic reward per step of the same rollout;
  * ``kl_update``: KL(pi_before || pi_after) of the fork's own update (how far PPO moved the actor);
  * ``kl_vs_w0``: KL(pi_after(w=0) || pi_after(w)): how much of that step the intrinsic reward
    changed. 0 at w = 0 by construction.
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

from benchmarks._common import cpu_probe_args, fork_after_warmup, two_maze_curriculum, print_table, write_probe  # noqa: E402
from cdan_jax.agent.networks import gaussian_kl
from cdan_jax.config import apply_preset
from cdan_jax.algo.trainer import Trainer

WEIGHTS = (0.0, 0.03, 0.1, 0.3)


def config(num_envs: int, iterations: int, curriculum: Path, weight: float, per_call: int):
    return apply_preset("smoke").replace(
        algo="de", curriculum=str(curriculum), num_envs=num_envs, unroll_length=100,
        num_minibatches=4, update_epochs=4, stage_steps=num_envs * 100 * (iterations + 1), episode_length=1000,
        hidden_sizes=(64, 64), disc_hidden=128, de_windows=min(32, num_envs), de_updates=4,
        diversity_reward=weight, iterations_per_call=per_call).validate()


def main(argv=None):
    a = cpu_probe_args(__doc__, argv)
    cur = two_maze_curriculum()

    warm = Trainer(config(a.num_envs, a.iterations, cur, 0.0, a.iterations))
    fork, obs, pi_before, trj, _ = fork_after_warmup(warm, 1)  # stage 2: line + corner1
    net = warm.networks

    rows, after = [], {}
    for w in WEIGHTS:
        tr = Trainer(config(a.num_envs, a.iterations, cur, w, 1))
        ts_w, m = tr.run_chunk(jax.tree.map(jnp.array, fork), tr.stage_data(1, stage_iteration=a.iterations))
        p_w = jax.tree.map(lambda x: x[0], ts_w.params["policy"])
        after[w] = net.policy_apply(p_w, obs)
        row = {"diversity_reward": w,
               "reward_diversity_per_step": float(jnp.mean(m["reward/diversity"])) if "reward/diversity" in m else 0.0,
               "reward_extrinsic_per_step": float(jnp.mean(trj.reward)),
               "kl_update": float(jnp.mean(gaussian_kl(pi_before, after[w]))),
               "kl_vs_w0": float(jnp.mean(gaussian_kl(after[0.0], after[w]))),
               "disc_accuracy": float(jnp.mean(m["disc/disc_accuracy"])) if "disc/disc_accuracy" in m else None}
        rows.append(row)
        print(json.dumps(row), flush=True)

    write_probe(a, "diversity_reward_cpu.py", rows)
    print_table(rows, [("w", "5.2f", "diversity_reward"), ("r_div/step", "10.4f", "reward_diversity_per_step"),
                       ("r_ext/step", "10.4f", "reward_extrinsic_per_step"), ("KL(update)", "11.2e", "kl_update"),
                       ("KL(vs w=0)", "11.2e", "kl_vs_w0")])


if __name__ == "__main__":
    main()
