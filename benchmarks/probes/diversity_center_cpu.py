"""CPU mechanism check of `--diversity-reward-center` (issue 10, beyond the paper), on a forked state.

    python benchmarks/probes/diversity_center_cpu.py [--num-envs 64] [--iterations 3] [--out FILE.json]

The warm-up is `diversity_reward_cpu.py`'s: a ``de`` trainer trains ``--iterations`` iterations on
stage 2 (line + corner1), then one fresh rollout [T, B] is taken from its state (seed 0). On that
one rollout, `Trainer._ppo_data` runs with ``--diversity-reward`` 0 and with 0.3 under each
centring. The critic is the warm-up's in every case, so the change in advantage, ``dadv =
adv(w=0.3) - adv(w=0)`` [T, B], is GAE of the weighted intrinsic reward alone (GAE is linear in
the reward): at each step, what the rest of the episode's intrinsic reward adds to the action's
advantage. Per centring, over the unmasked steps (the discriminator windows' mask):
  * ``reward_diversity``: the mean uncentred intrinsic reward per step (`reward/diversity`);
  * ``dadv_mean`` (and per maze): the mean push. Positive: continuing pays; negative: ending pays.
    This is the survival bonus (or charge) the GPU run showed (`benchmarks/results/cdan_probes/
    seeds_gpu_s106_108/README.md`). With ``context_step_mean`` it is 0 by construction: the check
    is that the trainer's path (window mask, GAE over the time-major rollout, labels) keeps it so;
  * ``dadv_sd``: the spread of the push over steps, the signal the reward still carries;
  * ``dadv_terminal``: the mean push on the steps where an episode terminates (fall or goal).
A third row, ``step_mean_pooled``, is not an option: it centres at each step over all the mazes
together (6e6db90's version, replaced before any run), computed here from the same logits with
GAE directly (`compute_gae` with zero values, as linearity gives), to show what pooling leaves per
maze. The same computation of the ``prior`` row must reproduce the trainer's (checked).
"""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import cpu_probe_args, fork_after_warmup, two_maze_curriculum, print_table, write_probe  # noqa: E402
from benchmarks.probes.diversity_reward_cpu import config  # noqa: E402
from cdan_jax.agent.discriminator import TrajectoryDiscriminator  # noqa: E402
from cdan_jax.algo import cdan_losses  # noqa: E402
from cdan_jax.algo.ppo_losses import compute_gae  # noqa: E402
from cdan_jax.algo.trainer import Trainer  # noqa: E402

WEIGHT = 0.3
CENTERS = ("prior", "context_step_mean")


def push_summary(dadv, mask_t, terminal, labels) -> dict:
    """``dadv``, ``mask_t``, ``terminal``: [T, B]; ``labels``: [B] -> the read-outs of the docstring."""
    n = jnp.sum(mask_t)
    mean = jnp.sum(dadv * mask_t) / n
    out = {"dadv_mean": float(mean),
           "dadv_sd": float(jnp.sqrt(jnp.sum(((dadv - mean) * mask_t) ** 2) / n)),
           "dadv_terminal": float(jnp.sum(dadv * terminal) / jnp.maximum(jnp.sum(terminal), 1.0)),
           "terminal_steps": int(jnp.sum(terminal))}
    for k in sorted({int(x) for x in labels}):
        m = mask_t * (labels == k)[None, :]
        out[f"dadv_mean_maze{k}"] = float(jnp.sum(dadv * m) / jnp.maximum(jnp.sum(m), 1.0))
    return out


def main(argv=None):
    a = cpu_probe_args(__doc__, argv)
    cur = two_maze_curriculum()
    warm = Trainer(config(a.num_envs, a.iterations, cur, 0.0, a.iterations))
    fork = fork_after_warmup(warm, 1)  # stage 2: line + corner1
    ts1 = jax.tree.map(lambda x: jnp.asarray(x[0]), fork.state)
    trj = fork.rollout
    d_batch = warm._window_batch(ts1, trj.batch_major(), ts1.env_state.info["maze_index"])  # as _iteration builds it
    mask_t = d_batch.mask.T  # [T, B]
    terminations = trj.done * (1.0 - trj.truncation)  # [T, B] as the trainer's GAE takes them
    terminal = terminations * mask_t

    data0, _ = jax.jit(warm._ppo_data)(ts1, trj, d_batch)
    rows = []
    for center in CENTERS:
        tr = Trainer(config(a.num_envs, a.iterations, cur, WEIGHT, 1).replace(diversity_reward_center=center).validate())
        data, m = jax.jit(tr._ppo_data)(ts1, trj, d_batch)
        row = {"center": center, "diversity_reward": WEIGHT, "reward_diversity": float(m["reward/diversity"]),
               **push_summary(data["adv"] - data0["adv"], mask_t, terminal, d_batch.labels)}
        rows.append(row)
        print(row, flush=True)

    # the pooled per-step centring, by linearity: GAE of w x r alone, zero values, the trainer's dones
    cfg = warm.config
    _, logits = warm.discriminator.apply(ts1.disc_params, d_batch.real, method=TrajectoryDiscriminator.per_step)
    r_prior = cdan_losses.diversity_reward(logits, d_batch.labels, d_batch.mask)  # [B, L]
    z = jnp.zeros_like(trj.reward)

    def gae_push(r):  # [B, L] -> [T, B]
        return compute_gae(WEIGHT * r.T, z, z, terminations, trj.done, cfg.gamma, cfg.gae_lambda)[0]

    by_hand = push_summary(gae_push(r_prior), mask_t, terminal, d_batch.labels)
    assert abs(by_hand["dadv_mean"] - rows[0]["dadv_mean"]) < 1e-4, (by_hand, rows[0])  # the trainer's prior row
    pooled = cdan_losses.center_per_context_step(r_prior, d_batch.mask, jnp.zeros_like(d_batch.labels), 1)
    row = {"center": "step_mean_pooled", "diversity_reward": WEIGHT, "reward_diversity": rows[0]["reward_diversity"],
           **push_summary(gae_push(pooled), mask_t, terminal, d_batch.labels)}
    rows.append(row)
    print(row, flush=True)

    write_probe(a, "diversity_center_cpu.py", rows)
    print_table(rows, [("center", ">18s", "center"), ("r_div/step", "10.4f", "reward_diversity"),
                       ("dadv mean", "10.4f", "dadv_mean"), ("dadv sd", "9.4f", "dadv_sd"),
                       ("dadv term", "10.4f", "dadv_terminal"), ("maze 0", "8.4f", "dadv_mean_maze0"),
                       ("maze 1", "8.4f", "dadv_mean_maze1")])


if __name__ == "__main__":
    main()
