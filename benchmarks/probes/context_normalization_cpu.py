"""What the running observation statistics do to a maze's context at its stage start (CPU, minutes).

The observation ends in the context: a one-hot of the maze, then a random part. brax's running
statistics (``running_statistics.update``, cumulative over the whole run, std floored at 1e-6)
normalise all of it. A maze's one-hot entry is 0 in every sample until its stage, so its std is
the floor, and the first envs of the new maze present ``1 / 1e-6`` to the networks.

Part 1 (``schedule``): the normalised one-hot entry ``z = (1 - mean) / std`` that an env of the
new maze shows the policy, at iteration i of each stage, under the ``gpu`` preset's schedule
(4096 envs x 100 steps per iteration, 50 iterations per stage, ``seen`` over the seven mazes).
The statistics are fed each iteration's expected maze shares as weights
(``running_statistics.update(..., weights=...)`` on the one-hot rows), with the rollout seeing
the statistics from before its own update, as in the trainer. Approximation: at a stage start,
episodes still running keep their old maze, so the real new-maze share ramps up over the first
iterations. That makes the real first values larger, not smaller.
``zero_shot``: z after training stage k for maze k+1, which is what the evaluation of an untrained
maze sees.

Part 2 (``policy``): a tiny trainer (`smoke` sizes) trains ``--iterations`` on line. Then, on one
batch of fresh envs in each maze, its policy's input is normalised both ways
(``normalize_context`` true, as trained, and false). Recorded: the largest |input|, the share of
the first hidden layer's tanh units that are saturated (|h| > 0.99), and the spread of the mean
action over the batch's different states (a saturated trunk answers every state alike).

    python benchmarks/probes/context_normalization_cpu.py --out benchmarks/results/cdan_probes/context_normalization_cpu.json
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics

from benchmarks._common import environment_stamp
from cdan_jax.algo.trainer import Trainer, stage_weights
from cdan_jax.config import apply_preset
from cdan_jax.env.mazes import MAZES_DIR

REPORT_ITERATIONS = (1, 2, 5, 10, 25, 50)


def schedule_rows(num_mazes: int, per_iteration: int, iterations: int, distribution: str) -> tuple[list, list]:
    """Part 1 -> (rows: one per stage and reported iteration, zero_shot: one per stage)."""
    eye = jnp.eye(num_mazes)
    stats = running_statistics.init_state(jnp.zeros(num_mazes))
    rows, zero_shot = [], []

    def seen_by(stats, k):  # the one-hot of an env of maze k as the networks see it [num_mazes]
        return np.asarray(running_statistics.normalize(eye[k], stats))

    for k in range(num_mazes):
        w = stage_weights(num_mazes, k, distribution)
        for i in range(1, iterations + 1):
            if i in REPORT_ITERATIONS:
                x = seen_by(stats, k)  # its own entry: (1 - mean) / std; the older mazes': -mean / std
                rows.append({"stage": k + 1, "iteration": i, "z_new_maze": float(x[k]),
                             "z_old_entries_min": float(x[:k].min()) if k else None})
            stats = running_statistics.update(stats, eye, weights=jnp.asarray(w) * per_iteration)
        if k + 1 < num_mazes:
            zero_shot.append({"after_stage": k + 1, "maze": k + 2, "z": float(seen_by(stats, k + 1)[k + 1])})
    return rows, zero_shot


def policy_rows(iterations: int, seed: int) -> list:
    """Part 2 on a tiny trainer trained on line -> one row per (maze, normalize_context)."""
    cur = pathlib.Path(tempfile.mkdtemp()) / "three.curriculum"
    cur.write_text("".join(f"{MAZES_DIR / n}.maze\n" for n in ("line", "corner1", "corner2")))
    cfg = apply_preset("smoke").replace(curriculum=str(cur), num_envs=32, unroll_length=20, num_minibatches=2,
                                        update_epochs=2, stage_steps=640 * iterations, episode_length=200,
                                        iterations_per_call=iterations, seeds=(seed,),
                                        normalize_context=True, normalize_position=True)  # as trained before 2026-12-24
    tr = Trainer(cfg)
    ts, _ = tr.run_chunk(tr.init(), tr.stage_data(0))
    one = jax.tree.map(lambda x: x[0], ts)
    raw_tr = Trainer(cfg.replace(normalize_context=False))
    params = one.params["policy"]
    first = params["params"]["trunk"]["hidden_0"]
    lo, hi = tr.env.observation_parts()["context"]
    rows = []
    for m, name in enumerate(("line", "corner1", "corner2")):
        keys = jax.random.split(jax.random.PRNGKey(100 + m), 64)
        obs = jax.vmap(tr.env.reset_to_maze, in_axes=(0, None))(keys, jnp.int32(m)).obs
        for flag, t in (("true (trained)", tr), ("false", raw_tr)):
            x = t._normalize(one.obs_stats, obs)
            h = jnp.tanh(x @ first["kernel"] + first["bias"])
            mean = tr.networks.policy_apply(params, x).mean
            rows.append({"maze": name, "trained_on": m == 0, "normalize_context": flag,
                         "max_abs_input": float(jnp.abs(x).max()),
                         "max_abs_context_input": float(jnp.abs(x[:, lo:hi]).max()),
                         "saturated_units": float((jnp.abs(h) > 0.99).mean()),
                         "mean_action_spread": float(mean.std(0).mean())})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=4, help="part 2: training iterations on line")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="context_normalization_cpu.json")
    args = p.parse_args(argv)
    t0 = time.time()
    gpu = apply_preset("gpu")
    rows, zero_shot = schedule_rows(7, gpu.num_envs * gpu.unroll_length, gpu.iterations_per_stage, gpu.task_distribution)
    for r in rows:
        print(f"stage {r['stage']} it {r['iteration']:>2}: new maze's one-hot enters at z = {r['z_new_maze']:.3g}")
    for r in zero_shot:
        print(f"zero-shot evaluation of maze {r['maze']} after stage {r['after_stage']}: z = {r['z']:.3g}")
    pol = policy_rows(args.iterations, args.seed)
    for r in pol:
        print(r)
    out = {**environment_stamp(), "command": "python " + " ".join(sys.argv), "wall_s": time.time() - t0,
           "schedule": {"num_envs": gpu.num_envs, "unroll_length": gpu.unroll_length,
                        "iterations_per_stage": gpu.iterations_per_stage, "task_distribution": gpu.task_distribution,
                        "rows": rows, "zero_shot": zero_shot},
           "policy": {"iterations_on_line": args.iterations, "seed": args.seed, "rows": pol}}
    pathlib.Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out} ({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
