"""Where one-slot feet miss walls, under random actions (issue 13; runs on a CPU in minutes).

The seven-maze env with one slot per foot, frictionless walls and the analytic collider (the
layout `gpu_walls.sh` times), N envs spread over the mazes, uniform random actions in [-1, 1],
the env's own auto-reset. After every control step it finds each sphere that overlaps a wall box
of its maze that none of its own slots held (as `ContinualAntMaze.missed_contacts`, from the
slots filled at the step's start: `ContinualAntMaze.unheld_overlaps`), and records for it: the 3-D depth (radius minus the signed
distance from its centre to the box), whether its centre is inside the box, whether it is over the
box's top (centre higher than the top), the torso's height, and whether the step ended the
episode by a fall. It prints and writes (``--out``) the counts, the depth distribution and the
deepest misses.

    python benchmarks/probes/missed_walls_cpu.py --envs 128 --steps 1000 --out /tmp/missed.json

Random actions rarely walk into walls (a trained gait does, `benchmarks/README.md`, "Missed wall
contacts"), so this shows what kinds of miss exist, not how often a trained gait makes them.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import environment_stamp
from cdan_jax.config import EnvConfig
from cdan_jax.env import mazes as mazes_lib
from cdan_jax.env.cam import ContinualAntMaze


def make_rollout(env: ContinualAntMaze, num_envs: int, steps: int):
    """jit(key) -> per step and env: depth [T, N, 5] of each sphere's deepest unheld overlap (0 if
    none), its centre's height over that box's top [T, N, 5], inside-box flags [T, N, 5], torso z
    [T, N], the fell flag [T, N] and the env's own `wall/missed_contact` [T, N] (a cross-check)."""
    maze_of_env = jnp.arange(num_envs) % env.num_mazes
    sphere_ids = jnp.asarray(env.scene.sphere_geom_ids)
    radius = jnp.asarray(env.mj_model.geom_size[env.scene.sphere_geom_ids, 0], jnp.float32)
    box_top = jnp.asarray(env.tables.box_centre)[..., 2] + jnp.asarray(env.tables.box_half)[..., 2]  # [M, K]

    def misses(model, data, maze):  # one env: [5] depth, height over that box's top, centre inside it
        d = env.unheld_overlaps(model, data, maze)  # [5, K]
        k = jnp.argmax(d, axis=1)  # [5] the deepest unheld box of each sphere
        depth = jnp.max(d, axis=1)
        return depth, data.geom_xpos[sphere_ids, 2] - box_top[maze][k], depth > radius

    def one_step(state, key):
        a = jax.random.uniform(key, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
        model = jax.vmap(lambda m, d: env.model_for(m, d)[0])(state.info["maze_index"], state.pipeline_state)
        nxt = jax.vmap(env.step_no_reset)(state, a)
        depth, over, inside = jax.vmap(misses)(model, nxt.pipeline_state, state.info["maze_index"])
        out = (depth, over, inside, nxt.pipeline_state.qpos[:, 2], nxt.metrics["fell"],
               nxt.metrics["wall/missed_contact"])
        return jax.vmap(env.auto_reset)(nxt), out

    @jax.jit
    def rollout(key):
        k0, k1 = jax.random.split(key)
        state = jax.vmap(env.reset_to_maze)(jax.random.split(k0, num_envs), maze_of_env)
        _, outs = jax.lax.scan(one_step, state, jax.random.split(k1, steps))
        return outs

    return rollout


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=128)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    mazes = mazes_lib.load_curriculum(mazes_lib.DEFAULT_CURRICULUM)
    env = ContinualAntMaze(maze_list=mazes, config=EnvConfig(
        foot_slots=1, wall_condim=1, wall_collider="analytic"))
    t0 = time.perf_counter()
    depth, over, inside, torso_z, fell, env_count = jax.device_get(
        make_rollout(env, args.envs, args.steps)(jax.random.PRNGKey(args.seed)))
    wall = time.perf_counter() - t0
    miss = depth > 0  # [T, N, 5]
    steps_with = miss.any(-1)
    deep = depth > 0.025
    res = {
        **environment_stamp(),
        "layout": "foot_slots=1, wall_condim=1, wall_collider=analytic (7 mazes)",
        "envs": args.envs, "steps": args.steps, "seed": args.seed, "wall_s": round(wall, 1),
        "env_steps": int(depth.shape[0] * depth.shape[1]),
        "missed_sphere_steps": int(miss.sum()),
        "missed_sphere_steps_by_the_env_metric": int(env_count.sum()),  # the same count, as the env logs it
        "missed_per_sphere_step": float(miss.sum() / miss.size),
        "env_steps_with_a_miss": int(steps_with.sum()),
        "deep_misses_over_0_025_m": int(deep.sum()),
        "deep_misses_centre_inside_box": int((deep & inside).sum()),
        "deep_misses_centre_over_box_top": int((deep & (over > 0)).sum()),
        "misses_by_sphere_torso_then_feet": [int(x) for x in miss.sum((0, 1))],
        "depth_quantiles_m": ({q: float(np.quantile(depth[miss], q)) for q in (0.5, 0.9, 0.99, 1.0)}
                              if miss.any() else {}),
        "torso_z_at_deep_misses_quantiles_m": ({q: float(np.quantile(np.broadcast_to(torso_z[..., None], depth.shape)[deep], q))
                                                for q in (0.0, 0.5, 1.0)} if deep.any() else {}),
        "fell_on_steps_with_a_deep_miss": float(fell[deep.any(-1)].mean()) if deep.any() else None,
        "fell_on_other_steps": float(fell[~deep.any(-1)].mean()),
    }
    order = np.argsort(depth, axis=None)[::-1][:10]
    res["deepest"] = [dict(zip(("step", "env", "sphere"), map(int, np.unravel_index(i, depth.shape))),
                           depth_m=float(depth.flat[i]), over_top_m=float(over.flat[i]),
                           inside=bool(inside.flat[i])) for i in order if depth.flat[i] > 0]
    for d in res["deepest"]:
        d["torso_z_m"] = float(torso_z[d["step"], d["env"]])
        d["fell"] = bool(fell[d["step"], d["env"]])
    print(json.dumps(res, indent=1))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
