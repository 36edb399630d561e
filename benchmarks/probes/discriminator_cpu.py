"""CPU mechanism check of the discriminator variants (issue 10, point 4), at a stage change.

    python benchmarks/probes/discriminator_cpu.py [--num-envs 32] [--iterations 3] [--out FILE.json]

A ``de`` trainer (64x64 tanh, 100-step unrolls, 200-step episodes so that a stage's mazes mix
within two iterations) trains ``--iterations`` iterations on stage 1 (line only). That state is
forked, and from it each discriminator variant trains ``2 * --iterations + 2`` iterations of
stage 2 (line + corner1), the moment where the H100 run of issue 10 saw the old discriminator
stuck near chance with 30-60% of its windows clipped. Variants (``--disc-input``,
``--disc-loss``, ``--disc-loss-clip``):

  * ``real / per_step / 0``: this repository's default;
  * ``real / per_step / 5``: the authors' code (their CE clip to [-5, 5]);
  * ``pred / window / 5``: the old default (the paper's wording: D sees predicted windows);
  * ``pred / per_step / 0`` and ``real / window / 0``: one change at a time.

Per variant: the training metrics of every iteration (``disc/disc_accuracy`` is measured on
whatever D trains on, predicted windows for ``pred``), and at the end, on one fresh rollout from
the variant's own final state, D's accuracy on REAL windows for all variants alike: per step
(each step's logits classify the prefix so far) and per window (window-mean logits), with the
fraction of corner1 windows in that rollout. The head sits on the critic (the default), so the
actor's rollouts differ between forks only through the critic's effect on PPO.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import cpu_probe_args, fork_after_warmup, two_maze_curriculum, print_table, write_probe  # noqa: E402
from cdan_jax.agent.discriminator import TrajectoryDiscriminator
from cdan_jax.algo import buffer as buffer_lib
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import apply_preset

VARIANTS = (("real", "per_step", 0.0), ("real", "per_step", 5.0), ("pred", "window", 5.0),
            ("pred", "per_step", 0.0), ("real", "window", 0.0))


def config(num_envs: int, warm: int, after: int, curriculum: Path, variant, per_call: int):
    d_in, d_loss, clip = variant
    return apply_preset("smoke").replace(
        algo="de", curriculum=str(curriculum), num_envs=num_envs, unroll_length=100,
        num_minibatches=4, update_epochs=4, stage_steps=num_envs * 100 * max(warm, after), episode_length=200,
        hidden_sizes=(64, 64), disc_hidden=128, de_windows=min(32, num_envs), de_updates=4,
        disc_input=d_in, disc_loss=d_loss, disc_loss_clip=clip, iterations_per_call=per_call).validate()


def real_window_accuracy(tr: Trainer, ts1, key) -> dict:
    """D's accuracy on the real windows of one fresh stage-2 rollout from ``ts1`` (one seed)."""
    start = ts1.env_state
    _, trj = jax.jit(tr.rollout)(ts1, start, key)
    w = trj.batch_major()  # [B, L]
    real = tr._normalize(ts1.obs_stats, w.final_obs)[..., : tr.state_size]
    mask = buffer_lib.window_mask(w.done)
    labels = start.info["maze_index"]
    _, step_logits = tr.discriminator.apply(ts1.disc_params, real, method=TrajectoryDiscriminator.per_step)
    step_ok = (jnp.argmax(step_logits, -1) == labels[:, None]) * mask
    win_ok = jnp.argmax(tr.discriminator.apply(ts1.disc_params, real, mask), -1) == labels
    return {"real_step_accuracy": float(step_ok.sum() / mask.sum()),
            "real_window_accuracy": float(jnp.mean(win_ok)),
            "corner1_share": float(jnp.mean(labels == 1))}


def main(argv=None):
    a = cpu_probe_args(__doc__, argv, num_envs=32)
    cur = two_maze_curriculum()
    after = 2 * a.iterations + 2

    warm = Trainer(config(a.num_envs, a.iterations, after, cur, VARIANTS[0], a.iterations))
    fork = fork_after_warmup(warm, 0).state  # stage 1: line only

    rows = []
    for v in VARIANTS:
        tr = Trainer(config(a.num_envs, a.iterations, after, cur, v, after))
        ts, m = tr.run_chunk(jax.tree.map(jnp.array, fork), tr.stage_data(1))
        curve = {k: np.asarray(m[k]).reshape(-1).round(4).tolist()
                 for k in ("disc/disc_accuracy", "disc/disc_loss", "disc/disc_clip_frac") if k in m}
        ts1 = jax.tree.map(lambda x: x[0], ts)
        row = {"disc_input": v[0], "disc_loss": v[1], "disc_loss_clip": v[2], "per_iteration": curve,
               **real_window_accuracy(tr, ts1, jax.random.PRNGKey(11))}
        rows.append(row)
        print(json.dumps(row), flush=True)

    write_probe(a, "discriminator_cpu.py", rows, stage2_iterations=after)  # "iterations": the warm-up's
    print_table(rows, [("input", ">5s", "disc_input"), ("loss", ">9s", "disc_loss"), ("clip", "4.0f", "disc_loss_clip"),
                       ("train acc (last)", "16.3f", lambda r: r["per_iteration"]["disc/disc_accuracy"][-1]),
                       ("clip frac (max)", "15.3f", lambda r: max(r["per_iteration"]["disc/disc_clip_frac"])),
                       ("real step acc", "13.3f", "real_step_accuracy"),
                       ("real window acc", "15.3f", "real_window_accuracy"), ("corner1 share", "13.3f", "corner1_share")])


if __name__ == "__main__":
    main()
