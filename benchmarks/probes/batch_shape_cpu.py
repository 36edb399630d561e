"""CPU check (issue 10): how far the same envs drift apart when only the batch they are stepped in grows.

    python benchmarks/probes/batch_shape_cpu.py [--num-envs 64] [--extra 16] [--steps 100] [--out FILE.json]

Why: at one seed, `--algo de` and `--algo de+sc` (or `sc`) differ in the first iteration's
training reward already (0.4581 against 0.4524, seed 100 of `cdan_probes/shaft_paper_cpu/`), while
`sc` and `de+sc` agree there to the bit. The modes with self-correction step R replay envs after
the B training envs; nothing in the training envs' inputs depends on R: the action noise is a
prefix-consistent draw (jax's partitionable threefry) and the policy MLP gives the same rows at any
batch size. What is left is the physics: MJX's vmapped step, compiled for [B] or [B + R] envs.

The probe resets B envs of the paper-cpu shaft configuration (seed 100; stage 1's maze, line),
steps them ``--steps`` steps under uniform random actions in [-1, 1], once as a batch of B and once
with ``--extra`` copies of the first envs appended, the same actions for the B, and reports per
step the largest |difference| of the B envs' observations, how many of them differ at all, and how
many have a torso x-y further apart than 1e-3 and 1e-2 (metres). A second [B] run checks that the
step is deterministic (0 difference). The defaults are `paper-cpu`'s ``num_envs``, ``replay_batch`` and ``unroll_length``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from benchmarks._common import environment_stamp  # noqa: E402
from cdan_jax.algo.trainer import Trainer  # noqa: E402
from cdan_jax.config import apply_preset  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def parse_args(argv=None):
    paper_cpu = apply_preset("paper-cpu")
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=paper_cpu.num_envs, help="B, the envs compared")
    ap.add_argument("--extra", type=int, default=paper_cpu.replay_batch, help="R, envs appended after them")
    ap.add_argument("--steps", type=int, default=paper_cpu.unroll_length, help="steps (one paper-cpu unroll)")
    ap.add_argument("--out", type=Path, default=None)
    return ap.parse_args(argv)


def main(argv=None) -> dict:
    a = parse_args(argv)
    B, R, T = a.num_envs, a.extra, a.steps
    cfg = apply_preset("paper-cpu").replace(
        curriculum=str(ROOT / "benchmarks" / "probes" / "shaft.curriculum"), algo="de", num_envs=B,
        num_minibatches=1, normalize_context=False, normalize_position=False).validate()
    tr = Trainer(cfg)
    env = tr.env
    start = jax.jit(tr._init_one)(100).env_state  # B reset envs, stage 1 (line)
    actions = jax.random.uniform(jax.random.PRNGKey(0), (T, B, env.action_size), minval=-1.0, maxval=1.0)

    def run(state, acts):
        """[T, N, A] actions -> (observations [T, N, O], torso x-y [T, N, 2]); no auto-reset inside
        T (the episodes are longer)."""
        def body(s, act):
            s = jax.vmap(env.step)(s, act)
            return s, (s.obs, s.pipeline_state.qpos[:, :2])
        return jax.lax.scan(body, state, acts)[1]

    t0 = time.time()
    small, small_xy = map(np.asarray, jax.jit(run)(start, actions))
    again, _ = map(np.asarray, jax.jit(run)(start, actions))
    big_state = jax.tree.map(lambda x: jnp.concatenate([x, x[:R]]), start)
    big_actions = jnp.concatenate([actions, actions[:, :R]], axis=1)
    big, big_xy = (x[:, :B] for x in map(np.asarray, jax.jit(run)(big_state, big_actions)))
    d = np.abs(small - big)  # [T, B, O]
    xy = np.linalg.norm(small_xy - big_xy, axis=-1)  # [T, B]
    rows = [{"step": t + 1, "max_abs_obs_diff": float(d[t].max()),
             "median_env_max_diff": float(np.median(d[t].max(-1))),
             "envs_not_bit_identical": int((d[t].max(-1) > 0).sum()), "max_torso_xy_diff": float(xy[t].max()),
             "envs_xy_apart_1e-3": int((xy[t] > 1e-3).sum()), "envs_xy_apart_1e-2": int((xy[t] > 1e-2).sum())}
            for t in range(T)]
    out = {"probe": "batch_shape_cpu", **environment_stamp(), "num_envs": B, "extra": R, "steps": T,
           "deterministic_same_shape": bool((small == again).all()),
           "seconds": round(time.time() - t0, 1), "rows": rows}
    for t in (1, 10, 25, 50, 75, 100):
        if t <= T:
            r = rows[t - 1]
            print(f"step {t:4d}  max |obs diff| {r['max_abs_obs_diff']:.3g}  median over envs "
                  f"{r['median_env_max_diff']:.3g}  envs differing {r['envs_not_bit_identical']}/{B}  "
                  f"torso x-y max {r['max_torso_xy_diff']:.3g}  envs apart "
                  f">1e-3: {r['envs_xy_apart_1e-3']}/{B}, >1e-2: {r['envs_xy_apart_1e-2']}/{B}")
    print("same shape twice bit-identical:", out["deterministic_same_shape"])
    if a.out:
        a.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
