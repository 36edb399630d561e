"""CPU mechanism check for CDAN's placement choices (issue 10): gradient norms per loss term and
the actor's KL across the policy-side DE phase, for each next-state head placement.

    python benchmarks/probes/mechanism_cpu.py [--num-envs 64] [--iterations 3] [--out FILE.json]

For each ``state_head`` in (actor, critic, separate) and L1 reduction (sum, mean) it trains a
small ``de`` trainer for a few iterations on line + corner1, then on one fresh rollout measures:
  * the gradient norm of each loss term on each network (PPO policy loss on the actor, value
    loss on the critic, the weighted L1 of eq. 4 on the head's network);
  * the scale that PPO's global-norm clip (max_grad_norm) then applies to the whole step, i.e.
    how much the L1 term shrinks the actor's PPO step;
  * KL(pi_before || pi_after) of the actor over one policy-side DE step, which must be exactly 0
    unless the head sits on the actor.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import cpu_probe_args, ppo_term_grads, two_maze_curriculum, print_table, write_probe  # noqa: E402
from cdan_jax.agent.discriminator import TrajectoryDiscriminator
from cdan_jax.agent.networks import gaussian_kl
from cdan_jax.algo import cdan_losses
from cdan_jax.algo.trainer import Trainer, _subtree_update, _set_lr
from cdan_jax.config import apply_preset


def norm(t):
    return float(optax.tree_utils.tree_norm(t))


def measure(head: str, reduction: str, num_envs: int, iterations: int, curriculum: Path) -> dict:
    cfg = apply_preset("smoke").replace(
        algo="de", curriculum=str(curriculum), num_envs=num_envs, unroll_length=100,
        num_minibatches=4, update_epochs=4, stage_steps=num_envs * 100 * iterations, episode_length=1000,
        hidden_sizes=(64, 64), disc_hidden=128, de_windows=min(32, num_envs), de_updates=4,
        state_head=head, state_loss_reduction=reduction, iterations_per_call=iterations).validate()
    tr = Trainer(cfg)
    ts = tr.init()
    ts, _ = tr.run_chunk(ts, tr.stage_data(1))  # a few iterations on stage 2 (line + corner1)
    ts1 = jax.tree.map(lambda x: x[0], ts)  # seed 0
    net = tr.networks
    _, trj = jax.jit(tr.rollout)(ts1, ts1.env_state, jax.random.PRNGKey(7))
    grads, batch = ppo_term_grads(tr, ts1, trj)
    g_pol, g_val, g_l1 = grads["policy"], grads["value"], grads["l1"]
    obs_n = batch.obs.reshape(trj.obs.shape)
    p = ts1.params
    total = jax.tree.map(lambda a, b, c: a + b + c, g_pol, g_val, g_l1)
    gnorm_total = norm(total)
    clip_scale = min(1.0, cfg.max_grad_norm / max(gnorm_total, 1e-12))
    gnorm_no_l1 = norm(jax.tree.map(lambda a, b: a + b, g_pol, g_val))

    # one policy-side DE step (eq. 3 through the predicted states, D fixed), PPO's shared Adam
    D = tr.discriminator
    labels = ts1.env_state.info["maze_index"]
    mask = jnp.ones((num_envs, cfg.unroll_length))

    def de(p):
        pred = net.state_apply(p, jnp.swapaxes(obs_n, 0, 1))
        _, lg = D.apply(ts1.disc_params, pred, method=TrajectoryDiscriminator.per_step)
        return cdan_losses.per_step_diversity_loss(lg, labels, mask)[0]

    g_de = jax.grad(de)(p)
    owner = net.state_owner
    p_after, _ = _subtree_update(tr.optimizer, g_de, _set_lr(ts1.opt_state, cfg.learning_rate), p, owner)
    before = net.policy_apply(p["policy"], batch.obs)
    after = net.policy_apply(p_after["policy"], batch.obs)
    kl = gaussian_kl(before, after)  # [N]
    return {
        "state_head": head, "l1_reduction": reduction, "owner": owner,
        "grad_norm": {"ppo_policy_on_actor": norm(g_pol["policy"]), "value_on_critic": norm(g_val["value"]),
                      "l1_on_owner": norm(g_l1[owner]), "l1_on_actor": norm(g_l1["policy"]),
                      "de_on_owner": norm(g_de[owner]), "de_on_actor": norm(g_de["policy"])},
        "global_norm_with_l1": gnorm_total, "global_norm_without_l1": gnorm_no_l1,
        "ppo_step_scale_from_clip": clip_scale,
        "ppo_step_scale_without_l1": min(1.0, cfg.max_grad_norm / max(gnorm_no_l1, 1e-12)),
        "actor_kl_over_one_de_step": float(jnp.mean(kl)),
    }


def main(argv=None):
    a = cpu_probe_args(__doc__, argv)
    cur = two_maze_curriculum()
    rows = []
    for head in ("actor", "critic", "separate"):
        for red in ("sum", "mean"):
            r = measure(head, red, a.num_envs, a.iterations, cur)
            rows.append(r)
            print(json.dumps(r), flush=True)
    write_probe(a, "mechanism_cpu.py", rows)
    print_table(rows, [("head", ">9s", "state_head"), ("L1", ">5s", "l1_reduction"),
                       ("|g_pg|", "8.3f", lambda r: r["grad_norm"]["ppo_policy_on_actor"]),
                       ("|g_v|", "8.3f", lambda r: r["grad_norm"]["value_on_critic"]),
                       ("|g_L1|", "8.2f", lambda r: r["grad_norm"]["l1_on_owner"]),
                       ("clip x", "7.4f", "ppo_step_scale_from_clip"), ("(no L1)", "7.4f", "ppo_step_scale_without_l1"),
                       ("KL(DE step)", "11.2e", "actor_kl_over_one_de_step")])


if __name__ == "__main__":
    main()
