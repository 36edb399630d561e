"""CPU mechanism check of what in `sc` moves the critic, part by part, on a forked state (issue 10).

    python benchmarks/probes/sc_parts_cpu.py [--num-envs 64] [--iterations 3] [--seed 0] [--out FILE.json]

Why: `sc` − baseline is level on the final average, but its zero-shot square2 NSD led the
baseline's on six seeds (post hoc; `cdan_probes/README.md`, the thirty-eighth session). The
registration for its replication predicts that the SC term itself carries almost nothing (its
gradient is 2.8e-4 to 1.6e-3 of PPO's on the critic), so that a lead, if it holds, sits in what
`sc` shares with `de` beside the baseline: the L1 of eq. 4 on the critic's trunk
(``state_loss_weight``), and the ``de_updates`` policy-side steps per iteration that reuse PPO's
Adam (``aux_optimizer="shared"``). With a gradient of about zero those steps still move the critic:
Adam's first moment is PPO's, so each step goes a further ``lr m / sqrt(v)`` along PPO's last
direction. This probe measures each part's share of the critic's motion and what each does to the
actor and the critic a few iterations on, so that the next GPU split is chosen on a measured size.

Set-up: the `gpu` preset shrunk to ``--num-envs`` envs with its 32 minibatches kept (so that the
``de_updates`` aux steps stand to PPO's 4 x 32 steps per iteration as on the GPU), one iteration
per call, on the probes' two mazes. An ``sc`` trainer trains ``--iterations`` iterations of stage 1
(line) and as many of stage 2 (line + corner1), so the memory holds windows of both mazes, and is
forked there. A second trainer differs only in ``aux_optimizer="separate"`` (its own Adam for the
aux steps: with a zero gradient its moments stay zero and its steps move nothing); its state has
the same structure (checked), so both start from the one fork. ``--iterations`` iterations of
stage 2 run per part, all with the fork's keys unless named:
  * ``sc``: the default; ``sc, other key``: another trainer key (the rollout's actions, the
    replay and the minibatches; the envs' own reset keys, ``env_state.info["rng"]``, stay the
    fork's), the noise floor of any change of the run;
  * ``sc_w0``: ``sc_weight = sc_disc_weight = 0``: the aux steps are PPO's momentum alone;
  * ``sc_w0, L1 0``: also ``state_loss_weight = 0``: the momentum steps without the head's L1;
  * ``sc_w0, separate``: the aux steps move nothing; the L1 is left;
  * ``PPO only``: ``sc_w0, separate, L1 0``: PPO's update alone, the baseline's update on this
    state and these keys (the discriminator and the memory still train, but nothing of theirs
    reaches the actor or the critic). It is every measure's reference. In its first iteration the
    next-state head still moves a little on the warm-up's L1 momentum in PPO's Adam (its
    ``state_head_step``), which V does not read.
Measures, on the critic as V(s) reads it (``params["value"]``'s trunk and value layer; the
next-state head's own layer, which only the L1 trains and V does not read, is left out and its
step reported apart) and on the actor:
  * after the first iteration, where every part with the fork's keys saw the same rollout and
    the same minibatches: ``|d critic|``, the norm of the part's critic minus PPO only's, over
    ``|PPO step|``, PPO only's critic step from the fork; and ``cos``, the cosine of that
    difference with PPO only's step (near 1: the part only lengthens PPO's step);
  * per iteration and part, the critic's and the actor's step norms;
  * after the last iteration, on one fresh rollout (seed 0) from PPO only's final state:
    ``kl_vs_ppo`` KL(pi_ppo || pi_part), ``value_rel_diff_vs_ppo`` and ``adv_rel_diff_vs_ppo``
    (critic_channel_cpu's `fork_measures`).
The expected first-iteration share of the momentum steps, for steps that all point one way, is
``sum_k b1^k / sqrt(b2^k)`` over the ``de_updates`` steps (about 3.1 for four) against the
``update_epochs x num_minibatches`` PPO steps: printed beside the measured one.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import cpu_probe_args, gpu_preset_at, print_table, two_maze_curriculum, write_probe  # noqa: E402
from benchmarks.probes.critic_channel_cpu import fork_measures  # noqa: E402
from benchmarks.probes.sc_variants_cpu import same_structure  # noqa: E402
from cdan_jax.algo.trainer import Trainer  # noqa: E402
from cdan_jax.config import apply_preset  # noqa: E402

OTHER_KEY = 12345
REF = "PPO only"
KEEP = ("ppo/grad_norm_value", "ppo/grad_norm_policy", "ppo/approx_kl", "disc/aux_grad_norm", "disc/sc_hidden_l2",
        "sc/rate", "env/reward_per_step")
# part -> (aux optimizer, which stage weights are zeroed, other key)
W0, L10 = ("sc_weight", "sc_disc_weight"), ("state_loss_weight",)
PARTS = {"sc": ("shared", (), False), "sc, other key": ("shared", (), True), "sc_w0": ("shared", W0, False),
         "sc_w0, L1 0": ("shared", W0 + L10, False), "sc_w0, separate": ("separate", W0, False),
         REF: ("separate", W0 + L10, False)}


def config(num_envs: int, iterations: int, curriculum, aux_optimizer: str, seed: int = 0):
    gpu = apply_preset("gpu")
    return gpu_preset_at(num_envs, algo="sc", curriculum=str(curriculum), aux_optimizer=aux_optimizer, seeds=(seed,),
                         num_minibatches=gpu.num_minibatches,
                         stage_steps=num_envs * gpu.unroll_length * 2 * iterations, iterations_per_call=1)


def adam_momentum_share(cfg) -> float:
    """The ``de_updates`` zero-gradient Adam steps' length over the PPO steps of one iteration,
    for steps that all point one way: sum_k b1^k / sqrt(b2^k) over (update_epochs x num_minibatches)
    (optax's defaults b1 0.9, b2 0.999, bias correction ignored)."""
    b1, b2 = 0.9, 0.999
    return sum(b1 ** k / np.sqrt(b2 ** k) for k in range(1, cfg.de_updates + 1)) / (
        cfg.update_epochs * cfg.num_minibatches)


def host(ts):
    return jax.device_get(jax.block_until_ready(ts))


def run_part(tr: Trainer, start, stage_of, n: int):
    """``n`` one-iteration calls of stage 2 from ``start`` (host state; run_chunk donates its input)
    -> (the host states after each call, the metrics of each call)."""
    states, metrics, ts = [], [], jax.tree.map(jnp.array, start)
    for i in range(n):
        ts, m = tr.run_chunk(ts, stage_of(i))
        states.append(host(ts))
        metrics.append({k: float(np.mean(m[k])) for k in KEEP if k in m})
        ts = jax.tree.map(jnp.array, states[-1])
    return states, metrics


HEAD = "state_pred"  # the next-state head's layer in the critic's parameters (agent/networks.py)


def flat(tree, head: bool | None = None) -> np.ndarray:
    """Seed 0's leaves of ``tree`` in one vector: all of them (``head`` None), the next-state head's
    alone (True), or all but the head's (False: what V(s) depends on, the trunk and the value layer)."""
    def keep(path):
        in_head = any(getattr(k, "key", None) == HEAD for k in path)
        return head is None or in_head == head
    return np.concatenate([np.ravel(np.asarray(x)[0]) for path, x in jax.tree_util.tree_leaves_with_path(tree)
                           if keep(path)])


def main(argv=None):
    a = cpu_probe_args(__doc__, argv, add=lambda ap: ap.add_argument(
        "--seed", type=int, default=0, help="the one trained seed: the fork's init and keys"))
    cur, it = two_maze_curriculum(), a.iterations
    trainers = {o: Trainer(config(a.num_envs, it, cur, o, a.seed)) for o in ("shared", "separate")}
    warm = trainers["shared"]
    ts = warm.init()
    for stage in (0, 1):  # the fork: `it` iterations of line, then `it` of line + corner1
        for i in range(it):
            ts, _ = warm.run_chunk(ts, warm.stage_data(stage, stage_iteration=i))
    fork = host(ts)
    if HEAD not in fork.params["value"]["params"]:  # the split below would keep everything
        raise SystemExit(f"no {HEAD!r} layer in the critic's parameters (state_head={warm.config.state_head!r})")
    shared = same_structure(trainers["separate"], fork)
    if not shared:
        raise SystemExit("the separate-optimizer trainer's state differs from the fork's: nothing to compare")
    print(json.dumps({"shared_fork": shared, "buffer_size_at_fork": int(fork.buffer.size[0]),
                      "momentum_share_expected": adam_momentum_share(warm.config)}), flush=True)

    zero = jnp.float32(0.0)
    states, metrics = {}, {}
    for name, (opt, zeroed, other) in PARTS.items():
        tr = trainers[opt]
        start = fork
        if other:
            start = start.replace(key=jax.vmap(jax.random.fold_in, in_axes=(0, None))(jnp.asarray(fork.key), OTHER_KEY))
            start = host(start)

        def stage_of(i, tr=tr, zeroed=zeroed):
            return tr.stage_data(1, stage_iteration=it + i).replace(**{k: zero for k in zeroed})
        states[name], metrics[name] = run_part(tr, start, stage_of, it)
        print(json.dumps({"part": name, "metrics": metrics[name]}), flush=True)

    # the critic as V(s) sees it: its trunk and value layer, without the next-state head, which only
    # the L1 trains (PPO only leaves it where it was) and which V does not read
    net = lambda ts, k: flat(ts.params[k], head=False if k == "value" else None)  # noqa: E731
    c0, p0 = net(fork, "value"), net(fork, "policy")
    ppo_step = net(states[REF][0], "value") - c0
    h0 = flat(fork.params["value"], head=True)
    ref_final = jax.tree.map(lambda x: x[0], states[REF][-1]).replace(buffer=None)
    _, trj = jax.jit(warm.rollout)(ref_final, ref_final.env_state, jax.random.PRNGKey(0))
    rows = []
    for name, (opt, zeroed, other) in PARTS.items():
        diff = net(states[name][0], "value") - net(states[REF][0], "value")
        prev_c, prev_p, prev_h, steps = c0, p0, h0, []
        for s in states[name]:
            c, p, h = net(s, "value"), net(s, "policy"), flat(s.params["value"], head=True)
            steps.append({"critic_step": float(np.linalg.norm(c - prev_c)), "actor_step": float(np.linalg.norm(p - prev_p)),
                          "state_head_step": float(np.linalg.norm(h - prev_h))})
            prev_c, prev_p, prev_h = c, p, h
        final = jax.tree.map(lambda x: x[0], states[name][-1]).replace(buffer=None)
        meas = {} if name == REF else {k.replace("_cdan", "_ppo"): v for k, v in
                                        fork_measures(warm, {"cdan": ref_final, name: final}, trj)[name].items()}
        nd = float(np.linalg.norm(diff))
        rows.append({"part": name, "aux_optimizer": opt, "zeroed": list(zeroed), "other_key": other,
                     "critic_diff_vs_ppo_over_ppo_step": nd / float(np.linalg.norm(ppo_step)),
                     "cos_with_ppo_step": float(diff @ ppo_step / (nd * np.linalg.norm(ppo_step))) if nd else None,
                     **meas, "steps": steps,
                     "metrics": {k: float(np.mean([m[k] for m in metrics[name] if k in m]))
                                 for k in KEEP if any(k in m for m in metrics[name])},
                     "per_iteration": metrics[name]})
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "per_iteration"}), flush=True)

    write_probe(a, "sc_parts_cpu.py", rows, flags=f"--seed {a.seed}", seed=a.seed, algo="sc",
                state_head=warm.config.state_head,
                num_minibatches=warm.config.num_minibatches, update_epochs=warm.config.update_epochs,
                de_updates=warm.config.de_updates, shared_fork=shared,
                buffer_size_at_fork=int(fork.buffer.size[0]),
                momentum_share_expected=adam_momentum_share(warm.config),
                ppo_critic_step_norm=float(np.linalg.norm(ppo_step)))
    print_table(rows, [("part", ">18s", "part"),
                       ("|d critic|/|PPO|", "16.4f", "critic_diff_vs_ppo_over_ppo_step"),
                       ("cos", "7.3f", lambda r: r["cos_with_ppo_step"] if r["cos_with_ppo_step"] is not None else 0.0),
                       ("|w g_aux|", "9.2e", lambda r: r["metrics"].get("disc/aux_grad_norm", 0.0)),
                       ("|g_V| PPO", "9.3f", lambda r: r["metrics"]["ppo/grad_norm_value"]),
                       ("KL vs PPO", "10.2e", lambda r: r.get("kl_vs_ppo", 0.0)),
                       ("dV rel", "7.4f", lambda r: r.get("value_rel_diff_vs_ppo", 0.0)),
                       ("dA rel", "7.4f", lambda r: r.get("adv_rel_diff_vs_ppo", 0.0))])
    print(f"expected momentum share (aligned steps): {adam_momentum_share(warm.config):.4f}")


if __name__ == "__main__":
    main()
