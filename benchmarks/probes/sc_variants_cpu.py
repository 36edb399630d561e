"""CPU mechanism check of the self-correction variants (issue 10, the `sc` row), on a forked state.

    python benchmarks/probes/sc_variants_cpu.py [--num-envs 64] [--iterations 3] [--out FILE.json]

Why: `sc` alone is level with the baseline on the GPU (README section 3). Two of its choices
follow the authors' code rather than the paper: ``sc_loss=hidden_l2`` (the L2 between the
discriminator's LSTM states on the stored real window and on the new predicted window; the
paper's eq. 5 is the soft-label minimax, ``soft_label``) and ``sc_replace=ended`` (a memory
window is replaced only where the new rollout is not worse AND its episode ended inside the
window; ``beaten``: whenever it is not worse). This probe checks what each choice changes in one
short stretch of training, against the run-to-run noise.

Set-up: an ``sc`` trainer (self-correction without DE; the `gpu` preset's networks and weights,
``--num-envs`` envs x 100 steps, 2 minibatches, the default head on the critic) trains
``--iterations`` iterations on stage 1 (line), then as many on stage 2 (line + corner1), so the
ring buffer holds windows of both mazes, and is forked there. The four variants are static
fields (each its own compiled program, its own `Trainer`); their `TrainState` has the same
structure and shapes (checked), so every fork starts from that one state. From it,
``--iterations`` more iterations of stage 2 run per fork:
  * ``hidden_l2 / ended``: the default (authors' code), the reference;
  * ``hidden_l2 / ended, other key``: the same with another rollout, replay and minibatch key:
    the noise floor that any change of the run brings;
  * ``hidden_l2 / ended, sc weight 0``: ``sc_weight = sc_disc_weight = 0``, the same key. The
    shared Adam still takes the SC steps on the critic with zero gradient (its momentum moves the
    critic), and the memory is still replayed and updated: only the term's gradient is off;
  * ``hidden_l2 / beaten``, ``soft_label / ended``, ``soft_label / beaten``: the same key;
  * ``hidden_l2 / ended + imitation 1`` and ``0.1``: the default plus self-imitation (beyond the
    paper, ``sc_imitation``): the actor's NLL of the stored actions of the replayed windows that
    beat the new rollout, ``sc_imitation_steps`` steps of PPO's Adam per iteration. One compiled
    program for both weights (the weight is traced); the same key.
Per fork:
  * the trainer's logged SC metrics, each averaged over the fork's iterations (and kept per
    iteration in the JSON): ``sc/rate`` the fraction of replayed windows whose stored return beats
    the new rollout's (eq. 5's condition, where the term acts), ``sc/replaced`` windows replaced
    in the memory per iteration, ``sc/new_return`` / ``sc/stored_return`` the replayed windows'
    discounted returns, and the term itself: ``disc/sc_hidden_l2`` (hidden_l2) or
    ``disc/sc_loss`` the soft cross entropy (soft_label, with ``disc/sc_agreement``);
  * ``|w g_sc|``: ``disc/aux_grad_norm``, the norm of the policy-side SC gradient
    (``sc_weight`` x eq. 5's gradient) on the network that carries the state head (the critic),
    per discriminator step: with algo `sc` nothing else has a policy-side gradient in that
    phase. Beside it ``ppo/grad_norm_value``, PPO's gradient on the critic per minibatch (value
    loss and the L1 of eq. 4, both on the critic). At the fork point, on its rollout, that PPO
    gradient is also split into the value loss and the L1 alone (``fork_point_grad_norms``);
  * on one fresh rollout (seed 0) from the fork's own final state, against the reference's
    final state, each with its own observation statistics (critic_channel_cpu's
    `fork_measures`): ``kl_vs_ref`` KL(pi_ref || pi_fork) of the actor, ``value_rel_diff_vs_ref``
    rms(V_fork - V_ref) / rms(V_ref) and ``adv_rel_diff_vs_ref`` rms(A_fork - A_ref) / std(A_ref)
    of the GAE advantages.
With the head on the critic the actor gets PPO's gradient only: a variant reaches it through the
critic's advantages and the rollouts that follow, from the second fork iteration on.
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

from benchmarks._common import (cpu_probe_args, fork_after_warmup, gpu_preset_at, ppo_term_grads,  # noqa: E402
                                two_maze_curriculum, print_table, write_probe)
from benchmarks.probes.critic_channel_cpu import fork_measures  # noqa: E402
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import apply_preset

REF = ("hidden_l2", "ended")
IMITATION = ("hidden_l2", "ended", "imitation")  # the default plus self-imitation (beyond the paper)
VARIANTS = (REF, ("hidden_l2", "beaten"), ("soft_label", "ended"), ("soft_label", "beaten"), IMITATION)
IMITATION_WEIGHTS = (1.0, 0.1)  # traced: one program for both
OTHER_KEY = 12345
KEEP = ("sc/rate", "sc/replaced", "sc/buffer_size", "sc/new_return", "sc/stored_return", "disc/sc_hidden_l2",
        "disc/sc_loss", "disc/sc_rate", "disc/sc_agreement", "disc/aux_grad_norm", "disc/disc_accuracy",
        "ppo/grad_norm_value", "ppo/grad_norm_policy", "ppo/approx_kl", "env/reward_per_step", "sc/imitation_nll",
        "sc/imitation_windows", "sc/imitation_grad_norm")


def config(num_envs: int, iterations: int, curriculum: Path, variant):
    sc_loss, sc_replace = variant[:2]
    # scope "all": the probe was run (sc_variants_cpu.json) before "past_stages" became the default
    extra = {"sc_imitation": IMITATION_WEIGHTS[0], "sc_imitation_scope": "all"} if variant == IMITATION else {}
    return gpu_preset_at(num_envs, algo="sc", curriculum=str(curriculum), sc_loss=sc_loss, sc_replace=sc_replace,
                         **extra,
                         stage_steps=num_envs * apply_preset("gpu").unroll_length * 2 * iterations,
                         iterations_per_call=iterations)


def same_structure(tr: Trainer, state) -> bool:
    """Whether ``tr``'s TrainState has the pytree structure, shapes and dtypes of ``state``."""
    spec = jax.eval_shape(tr.init)
    if jax.tree.structure(spec) != jax.tree.structure(state):
        return False
    return all(a.shape == np.shape(b) and a.dtype == np.asarray(b).dtype
               for a, b in zip(jax.tree.leaves(spec), jax.tree.leaves(state)))


def critic_grad_norms(tr: Trainer, ts1, trj) -> dict:
    """PPO's gradient on the critic at ``ts1`` (one seed) on the rollout ``trj`` [T, B], split into
    the weighted value loss and the weighted L1 of eq. 4 (mechanism_cpu's terms)."""
    g, _ = ppo_term_grads(tr, ts1, trj)
    owner = tr.networks.state_owner
    return {"value_loss_on_critic": float(optax.tree_utils.tree_norm(g["value"]["value"])),
            f"l1_on_{owner}": float(optax.tree_utils.tree_norm(g["l1"][owner])),
            "value_plus_l1_on_critic": float(optax.tree_utils.tree_norm(
                jax.tree.map(jnp.add, g["value"]["value"], g["l1"]["value"])))}


def main(argv=None):
    a = cpu_probe_args(__doc__, argv)
    cur = two_maze_curriculum()
    it = a.iterations

    trainers = {v: Trainer(config(a.num_envs, it, cur, v)) for v in VARIANTS}
    ref = trainers[REF]
    ts, _ = ref.run_chunk(ref.init(), ref.stage_data(0))  # stage 1: line
    fork, _, _, trj, warm_m = fork_after_warmup(ref, 1, start=ts)  # stage 2: line + corner1
    fork1 = jax.tree.map(lambda x: x[0], fork)
    shared = {"/".join(v): same_structure(tr, fork) for v, tr in trainers.items()}
    warm = {"/".join(v): fork for v in VARIANTS}
    for v, tr in trainers.items():  # fallback: a variant whose state differs warms up on its own, same seed
        if not shared["/".join(v)]:
            t, _ = tr.run_chunk(tr.init(), tr.stage_data(0))
            warm["/".join(v)] = fork_after_warmup(tr, 1, start=t).state
    grads_at_fork = critic_grad_norms(ref, fork1, trj)
    print(json.dumps({"shared_fork": shared, "buffer_size_at_fork": int(fork1.buffer.size),
                      "fork_point_grad_norms": grads_at_fork}), flush=True)

    stage_of = {v: tr.stage_data(1, stage_iteration=it) for v, tr in trainers.items()}
    zero = jnp.float32(0.0)
    runs = {"hidden_l2 / ended": (REF, stage_of[REF], None),
            "hidden_l2 / ended, other key": (REF, stage_of[REF], OTHER_KEY),
            "hidden_l2 / ended, sc weight 0": (REF, stage_of[REF].replace(sc_weight=zero, sc_disc_weight=zero), None),
            **{" / ".join(v): (v, stage_of[v], None) for v in VARIANTS if v not in (REF, IMITATION)},
            **{f"hidden_l2 / ended + imitation {w:g}": (IMITATION, stage_of[IMITATION].replace(
                sc_imitation=jnp.float32(w)), None) for w in IMITATION_WEIGHTS}}
    finals, metrics, curves = {}, {}, {}
    for name, (v, sd, key) in runs.items():
        start = jax.tree.map(jnp.array, warm["/".join(v)])
        if key is not None:
            start = start.replace(key=jax.vmap(jax.random.fold_in, in_axes=(0, None))(start.key, key))
        ts_f, m = trainers[v].run_chunk(start, sd)
        ts1 = jax.tree.map(lambda x: x[0], jax.device_get(ts_f))
        finals[name] = ts1.replace(buffer=None)  # the measures need params, statistics, env state
        metrics[name] = {k: float(np.mean(m[k])) for k in KEEP if k in m}
        curves[name] = {k: np.asarray(m[k]).reshape(-1).round(5).tolist() for k in KEEP if k in m}
        print(json.dumps({"fork": name, "metrics": metrics[name]}), flush=True)

    roll = jax.jit(ref.rollout)
    ref_name = "hidden_l2 / ended"
    rows = []
    for name, (v, sd, key) in runs.items():
        ts1 = finals[name]
        _, trj_f = roll(ts1, ts1.env_state, jax.random.PRNGKey(0))  # a fresh rollout from the fork's end
        meas = {} if name == ref_name else {
            k.replace("_cdan", "_ref"): x for k, x in
            fork_measures(ref, {"cdan": finals[ref_name], name: ts1}, trj_f)[name].items()}
        mm = metrics[name]
        w = float(sd.sc_weight)
        g = mm.get("disc/aux_grad_norm", float("nan"))
        rows.append({"fork": name, "sc_loss": v[0], "sc_replace": v[1], "other_key": key is not None,
                     "sc_imitation": float(sd.sc_imitation),
                     "sc_weight": w, "shared_fork": shared["/".join(v)],
                     "sc_term": mm.get("disc/sc_hidden_l2", mm.get("disc/sc_loss", float("nan"))),
                     "sc_grad_norm_weighted": g, "sc_grad_norm_unweighted": g / w if w else None,
                     "sc_over_ppo_value_grad": g / mm["ppo/grad_norm_value"],
                     **meas, "metrics": mm, "per_iteration": curves[name]})
        print(json.dumps({k: r for k, r in rows[-1].items() if k != "per_iteration"}), flush=True)

    write_probe(a, "sc_variants_cpu.py", rows, algo="sc", state_head=ref.config.state_head,
                shared_fork=shared, buffer_size_at_fork=int(fork1.buffer.size),
                fork_point_grad_norms=grads_at_fork,
                warmup_sc_metrics={k: float(np.mean(warm_m[k])) for k in KEEP if k.startswith("sc/") and k in warm_m})
    print_table(rows, [("fork", ">30s", "fork"), ("sc/rate", "7.3f", lambda r: r["metrics"]["sc/rate"]),
                       ("replaced", "8.2f", lambda r: r["metrics"]["sc/replaced"]),
                       ("SC term", "8.4f", "sc_term"), ("|w g_sc|", "9.2e", "sc_grad_norm_weighted"),
                       ("|g_V| PPO", "9.3f", lambda r: r["metrics"]["ppo/grad_norm_value"]),
                       ("ratio", "8.1e", "sc_over_ppo_value_grad"),
                       ("imit NLL", "8.3f", lambda r: r["metrics"].get("sc/imitation_nll", float("nan"))),
                       ("KL vs ref", "10.2e", lambda r: r.get("kl_vs_ref", 0.0)),
                       ("dV rel", "7.4f", lambda r: r.get("value_rel_diff_vs_ref", 0.0)),
                       ("dA rel", "7.4f", lambda r: r.get("adv_rel_diff_vs_ref", 0.0))])


if __name__ == "__main__":
    main()
