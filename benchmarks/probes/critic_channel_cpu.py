"""CPU mechanism check of how far CDAN's terms move the actor (issue 10), on a forked state.

    python benchmarks/probes/critic_channel_cpu.py [--num-envs 64] [--iterations 3] [--out FILE.json]

Why: in Table 1 at the `gpu` preset no CDAN mode separates from the baseline. In the authors'
placement (`state_head=critic`, the default) the actor gets PPO's gradient only. DE and SC can
then reach the policy only through the critic: through the advantages and through the rollouts
that follow. This probe measures that channel against the run-to-run noise.

For each head placement (critic: the authors' code; actor: the paper's wording), a ``de+sc``
trainer trains ``--iterations`` iterations on stage 1 (line), then the same number on stage 2
(line + corner1), and is forked there. From the fork, ``--iterations`` more iterations of
stage 2 run three times, in the same compiled program (the weights are traced):
  * ``cdan``: the default weights;
  * ``ppo only``: ``de_weight = sc_weight = state_loss_weight = 0`` and the same key. The shared
    Adam still takes the DE and SC steps, with zero gradient (its momentum still moves the head's
    network), so both forks take the same steps. The discriminator trains and does not reach them;
  * ``cdan, other key``: the default weights with another rollout and minibatch key: the noise
    that any change of the run would bring;
  * ``de, sc weights x10`` and ``x100``: ``de_weight`` and ``sc_weight`` scaled, the same key:
    how much larger they must be to move the actor past the noise.
Measured on the fork's rollout (seed 0), each fork with its own observation statistics:
  * ``kl_vs_cdan``: KL(pi_cdan || pi_fork) of the actor, a mean over the rollout's observations;
  * ``value_rel_diff_vs_cdan``: rms(V_fork - V_cdan) / rms(V_cdan);
  * ``adv_rel_diff_vs_cdan``: rms(A_fork - A_cdan) / std(A_cdan) of the GAE advantages on that
    rollout (gamma, lambda of the config), each with its fork's critic: what the actor's next
    PPO step would see differently.
``cdan`` against ``ppo only`` is the effect of DE + SC. ``cdan`` against ``cdan, other key`` is
the noise floor.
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

from benchmarks._common import (cpu_probe_args, fork_after_warmup, gpu_preset_at, two_maze_curriculum,  # noqa: E402
                                print_table, write_probe)
from cdan_jax.agent.networks import gaussian_kl
from cdan_jax.algo.ppo_losses import compute_gae
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import apply_preset


def config(num_envs: int, iterations: int, curriculum: Path, head: str):
    return gpu_preset_at(num_envs, algo="de+sc", curriculum=str(curriculum), state_head=head,
                         stage_steps=num_envs * apply_preset("gpu").unroll_length * 2 * iterations,
                         iterations_per_call=iterations)


def fork_measures(tr: Trainer, forks: dict, trj) -> dict:
    """Per fork: the actor's KL from the ``cdan`` fork, the critic's relative difference and the
    advantages' relative difference on the rollout ``trj`` [T, B, ...] (seed 0's)."""
    cfg, net = tr.config, tr.networks

    def heads(ts):
        obs = tr._normalize(ts.obs_stats, trj.obs)
        nxt = tr._normalize(ts.obs_stats, trj.final_obs)
        pi = net.policy_apply(ts.params["policy"], obs.reshape(-1, obs.shape[-1]))
        v, nv = net.value_apply(ts.params["value"], obs), net.value_apply(ts.params["value"], nxt)
        adv, _ = compute_gae(trj.reward, v, nv, trj.done * (1 - trj.truncation), trj.done,
                             cfg.gamma, cfg.gae_lambda)
        return pi, np.asarray(v).ravel(), np.asarray(adv).ravel()

    out = {name: heads(ts) for name, ts in forks.items()}
    pi_c, v_c, a_c = out["cdan"]
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))
    return {name: {"kl_vs_cdan": float(jnp.mean(gaussian_kl(pi_c, pi))),
                   "value_rel_diff_vs_cdan": rms(v - v_c) / rms(v_c),
                   "adv_rel_diff_vs_cdan": rms(a - a_c) / float(np.std(a_c))}
            for name, (pi, v, a) in out.items() if name != "cdan"}


def measure(head: str, num_envs: int, iterations: int, curriculum: Path) -> list[dict]:
    tr = Trainer(config(num_envs, iterations, curriculum, head))
    ts, _ = tr.run_chunk(tr.init(), tr.stage_data(0))
    fork, _, _, trj, _ = fork_after_warmup(tr, 1, start=ts)

    stage = tr.stage_data(1, stage_iteration=iterations)
    zero = jnp.float32(0.0)
    runs = {"cdan": (stage, None),
            "ppo only": (stage.replace(de_weight=zero, sc_weight=zero, state_loss_weight=zero), None),
            "cdan, other key": (stage, 12345),
            **{f"de, sc weights x{k}": (stage.replace(de_weight=stage.de_weight * k, sc_weight=stage.sc_weight * k), None)
               for k in (10, 100)}}
    forks, metrics = {}, {}
    for name, (sd, key) in runs.items():
        start = jax.tree.map(jnp.array, fork)
        if key is not None:
            start = start.replace(key=jax.vmap(jax.random.fold_in, in_axes=(0, None))(start.key, key))
        ts_f, m = tr.run_chunk(start, sd)
        forks[name] = jax.tree.map(lambda x: x[0], jax.device_get(ts_f))
        metrics[name] = {k: float(np.mean(m[k])) for k in
                         ("ppo/grad_norm_policy", "ppo/grad_norm_value", "ppo/approx_kl",
                          "disc/disc_accuracy", "env/reward_per_step") if k in m}
    measures = fork_measures(tr, forks, trj)
    return [{"state_head": head, "fork": name, **measures[name], "metrics": metrics[name],
             "metrics_cdan": metrics["cdan"]} for name in measures]


def main(argv=None):
    a = cpu_probe_args(__doc__, argv)
    cur = two_maze_curriculum()
    rows = []
    for head in ("critic", "actor"):
        for r in measure(head, a.num_envs, a.iterations, cur):
            rows.append(r)
            print(json.dumps(r), flush=True)
    write_probe(a, "critic_channel_cpu.py", rows)
    print_table(rows, [("head", ">7s", "state_head"), ("fork", ">21s", "fork"),
                       ("KL vs cdan", "11.2e", "kl_vs_cdan"), ("dV rel", "8.4f", "value_rel_diff_vs_cdan"),
                       ("dA rel", "8.4f", "adv_rel_diff_vs_cdan")])


if __name__ == "__main__":
    main()
