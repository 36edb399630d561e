"""CPU mechanism check (issue 10): what self-correction's policy-side term changes beside DE, on a forked state.

    python benchmarks/probes/sc_beside_de_cpu.py RUN_DIR --checkpoint N [--out FILE.json]

Why: on the CPU shaft probe, `de+sc` ends 8.2 ± 5.0 points under the same run with `--sc-weight 0`
(`shaft_paper_cpu/descw0_s10*/`), though SC's gradient in the aux step is about 1% of DE's. This
probe measures the term's direct effect in one iteration, where everything else is held fixed.

RUN_DIR is a `de+sc` run directory with checkpoints (its config.json builds the trainer; a
`descw0` run: the DE-trained state, SC off so far). Its checkpoint ``--checkpoint`` (one saved at a
stage's end, before the last stage) is restored, and from it, with the same key, one iteration of
the next stage runs per variant:
  a. DE and SC (``de_weight`` 1, ``sc_weight`` the default 0.0033);
  b. DE alone (``sc_weight`` 0);
  c. SC alone (``de_weight`` 0);
  d. neither (both 0: the aux steps are then momentum steps of PPO's Adam alone);
  a'. as a with another key: the noise floor of the iteration (another rollout and minibatches).
Weights are traced `StageData` fields, so one compiled program serves every variant. Within one
iteration the rollout and the PPO update come first and are the same in a-d; the variants differ
only in the aux steps that follow (`Trainer.discriminator_update`). Per layer of the critic (the
head's network with ``state_head=critic``):
  * ``|d_iter|``: the iteration's change of the parameters (b against the checkpoint);
  * ``|d_sc|`` = |a - b| (SC's part of the step, DE beside it), ``|d_de|`` = |a - c| (DE's, SC
    beside it), ``|d_none_vs_start|`` = |d - checkpoint| (PPO's step and the aux momentum steps);
  * ``cos(d_sc, d_de)``;
  * ``|d_key|`` = |a - a'|: how far another key moves the same iteration.
The same split (a, b, c) is repeated under ``--keys`` key shifts, each with its ``sc/rate`` and
``cos(d_sc, d_de)`` (over the owner and per layer): SC acts only where a replayed window's stored
return beats the new rollout's, which one key may not give. Then one more call
(``iterations_per_call`` iterations) from a, b and a' each, to see how the SC term's difference
grows against the key's (|a - b| against |a - a'| over all parameters).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import environment_stamp  # noqa: E402
from cdan_jax.algo.trainer import Trainer  # noqa: E402
from cdan_jax.config import TrainConfig  # noqa: E402
from cdan_jax.run.checkpoints import Checkpoints  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--checkpoint", type=int, required=True,
                    help="checkpoint number (a run keeps its last two: of three stages, 1 is after stage 2)")
    ap.add_argument("--keys", type=int, default=6, help="key shifts of the one-iteration split (0 = the run's own key)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)

    cfg = TrainConfig.from_dict(json.loads((a.run_dir / "config.json").read_text()))
    assert cfg.algo == "de+sc", cfg.algo
    tr = Trainer(cfg)
    ckpt = Checkpoints(a.run_dir / "checkpoints")
    state, progress = ckpt.restore(a.checkpoint, jax.eval_shape(tr.init))
    steps = ckpt.steps()
    ckpt.close()
    host = jax.device_get(state)
    stage_index = progress["stage"]  # the next stage to train (0-based)
    assert progress["stage_iteration"] == 0, progress  # a checkpoint at a stage's end
    if stage_index >= len(tr.maze_list):
        raise SystemExit(f"checkpoint {a.checkpoint} is after the last stage ({progress['stage']} done): "
                         f"take an earlier one ({steps})")
    owner = tr.networks.state_owner
    sc_default = TrainConfig().sc_weight
    base = tr.stage_data(stage_index, 0, active=1)  # one iteration per call

    variants = {"a_de_sc": (1.0, sc_default), "b_de": (1.0, 0.0), "c_sc": (0.0, sc_default), "d_none": (0.0, 0.0)}
    runs = {}

    def run(variant, key_shift=0):
        """(state, metrics) after one iteration of ``variant`` from the checkpoint, each run once."""
        if (variant, key_shift) not in runs:
            de_w, sc_w = variants[variant]
            ts = jax.tree.map(jnp.array, host)
            if key_shift:
                ts = ts.replace(key=jax.vmap(lambda k: jax.random.fold_in(k, key_shift))(ts.key))
            out, m = tr.run_chunk(ts, base.replace(de_weight=jnp.float32(de_w), sc_weight=jnp.float32(sc_w)))
            runs[variant, key_shift] = jax.device_get(out), jax.device_get(m)
        return runs[variant, key_shift]

    res = {k: run(k) for k in variants}
    res["a_other_key"] = run("a_de_sc", key_shift=1)
    p = {k: v[0].params[owner] for k, v in res.items()}
    start = host.params[owner]
    diff, norm = optax.tree_utils.tree_sub, lambda t: float(optax.tree_utils.tree_norm(t))  # noqa: E731

    def cos(x, y) -> float:
        """Cosine between two parameter trees (or two arrays); 0 where either is zero."""
        return float(optax.tree_utils.tree_vdot(x, y)) / max(norm(x) * norm(y), 1e-30)

    d_sc, d_de, d_iter = diff(p["a_de_sc"], p["b_de"]), diff(p["a_de_sc"], p["c_sc"]), diff(p["b_de"], start)
    d_key, d_none = diff(p["a_de_sc"], p["a_other_key"]), diff(p["d_none"], start)
    layers = []
    for (path, s), de_, it, ky, no in zip(jax.tree_util.tree_leaves_with_path(d_sc), jax.tree.leaves(d_de),
                                          jax.tree.leaves(d_iter), jax.tree.leaves(d_key), jax.tree.leaves(d_none)):
        ns, nd = norm(s), norm(de_)
        layers.append({"layer": jax.tree_util.keystr(path), "d_iter": norm(it), "d_sc": ns,
                       "d_de": nd, "cos_sc_de": cos(s, de_),
                       "d_key": norm(ky), "d_none_vs_start": norm(no)})
    metrics = {k: {m: float(np.nanmean(v[1][m])) for m in ("disc/aux_grad_norm", "disc/sc_hidden_l2", "sc/rate",
                                                            "ppo/approx_kl") if m in v[1]} for k, v in res.items()}
    total = {k: norm(t) for k, t in
             {"d_iter": d_iter, "d_sc": d_sc, "d_de": d_de, "d_key": d_key, "d_none_vs_start": d_none}.items()}

    # the same one-iteration split under other keys: SC acts only where a replayed window beat the
    # new rollout (sc/rate), which one key may not give
    per_key = []
    for shift in range(a.keys):
        ra, rb, rc = (run(k, key_shift=shift) for k in ("a_de_sc", "b_de", "c_sc"))
        pa, pb, pc = (r[0].params[owner] for r in (ra, rb, rc))
        ks, kd = diff(pa, pb), diff(pa, pc)
        per_key.append({"key_shift": shift, "sc_rate": float(np.nanmean(ra[1]["sc/rate"])),
                        "d_sc": norm(ks), "d_de": norm(kd), "d_iter": norm(diff(pb, start)),
                        # does SC's part push with DE's or against it (all of the owner's parameters)?
                        "cos_sc_de": cos(ks, kd),
                        "cos_sc_de_per_layer": [cos(x, y) for x, y in zip(jax.tree.leaves(ks), jax.tree.leaves(kd))]})

    # one call (iterations_per_call iterations) more from a and b, and from a' for the key's spread
    full = tr.stage_data(stage_index, 1)
    grown = {}
    for k in ("a_de_sc", "b_de", "a_other_key"):
        de_w, sc_w = variants.get(k, variants["a_de_sc"])  # a' has a's weights
        ts = jax.tree.map(jnp.array, res[k][0])
        out, _ = tr.run_chunk(ts, full.replace(de_weight=jnp.float32(de_w), sc_weight=jnp.float32(sc_w)))
        grown[k] = jax.device_get(out).params
    gap = lambda x, y: norm(diff(grown[x], grown[y]))  # noqa: E731
    later = {"iterations": 1 + cfg.iterations_per_call,
             "all_params_a_vs_b": gap("a_de_sc", "b_de"), "all_params_a_vs_other_key": gap("a_de_sc", "a_other_key")}

    out = {"probe": "sc_beside_de_cpu", **environment_stamp(), "run_dir": str(a.run_dir), "checkpoint": a.checkpoint,
           "stage_trained_next": stage_index + 1, "owner": owner, "sc_weight": sc_default, "totals": total,
           "layers": layers, "metrics_per_variant": metrics, "per_key": per_key, "later": later}
    print(f"one iteration of stage {stage_index + 1} from checkpoint {a.checkpoint}, on `{owner}` "
          f"(norms of parameter changes):")
    print(" ".join(f"{k} {v:.3g}" for k, v in total.items()))
    for r in layers:
        print(f"  {r['layer'][:60]:60s} iter {r['d_iter']:.3g}  sc {r['d_sc']:.3g}  de {r['d_de']:.3g}  "
              f"cos {r['cos_sc_de']:+.2f}  key {r['d_key']:.3g}")
    print("per variant:", json.dumps(metrics))
    for r in per_key:
        print(f"  key shift {r['key_shift']}: sc/rate {r['sc_rate']:.3f}  |d_sc| {r['d_sc']:.3g}  "
              f"|d_de| {r['d_de']:.3g}  |d_iter| {r['d_iter']:.3g}  cos(sc, de) {r['cos_sc_de']:+.2f}  "
              f"per layer {' '.join(f'{c:+.2f}' for c in r['cos_sc_de_per_layer'])}")
    print("after", later["iterations"], "iterations, all parameters:", json.dumps(later))
    if a.out:
        a.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
