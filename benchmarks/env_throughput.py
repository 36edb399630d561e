"""Control steps per second of the CAM env: the plain ant against the seven-maze batch.

Every design runs in this one process on this one device: `none` (the plain ant,
no walls: the baseline), and the seven-maze batch with the wall layouts of
`cdan_jax.env.scene` (`nearest`: five spheres x M private slots; `union`: five spheres
x every box of the largest maze). Envs are spread over the seven mazes
(env i in maze i % 7), random actions, auto-reset on. Each timing is a jitted
`lax.scan` of `--steps` control steps (5 physics steps each), after a compile
run; the median of `--repeats` runs is reported, with the ratio to `none` at the
same env count. Physical checks from the same runs: NaN steps, slot overflows
and steps with the torso centre inside a wall box.

    python benchmarks/env_throughput.py --sizes 1024,4096,16384,32768
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401  (lets `python benchmarks/env_throughput.py` find `benchmarks._common`)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import argparse
import statistics

import jax
import jax.numpy as jnp

from benchmarks._common import environment_stamp, timed, write_result
from cdan_jax.env.cam import ContinualAntMaze, EnvConfig


def make_random_step(env: ContinualAntMaze, num_envs: int):
    """``body((state, acc), key)`` for `lax.scan`: one batched env step with uniform random
    actions, adding [NaN steps, slot overflows, torso-in-wall steps, episode ends, missed wall
    contacts (spheres on a box no slot held; counted only for one-slot layouts)] to ``acc [5]``."""
    lo = env._box_centre[..., :2] - env._box_half[..., :2]
    hi = env._box_centre[..., :2] + env._box_half[..., :2]

    def inside_wall(maze, xy):
        inside = jnp.all((xy >= lo[maze]) & (xy <= hi[maze]), -1) & env._box_valid[maze]
        return jnp.any(inside)

    def body(carry, k):
        s, acc = carry
        a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
        s = jax.vmap(env.step)(s, a)
        xy = jnp.stack([s.metrics["x"], s.metrics["y"]], -1)
        # the maze of the step is the pre-reset one: skip steps that ended an episode (their
        # info already holds the next episode's maze)
        walls = (jax.vmap(inside_wall)(s.info["maze_index"], xy) & (s.done == 0)
                 if env.config.wall_mode != "none" else jnp.zeros(num_envs, bool))
        acc = acc + jnp.stack([s.metrics["nan"].sum(), s.metrics["wall/slot_overflow"].sum(),
                               walls.sum().astype(jnp.float32), s.done.sum(),
                               s.metrics.get("wall/missed_contact", jnp.zeros(num_envs)).sum()])
        return (s, acc), None

    return body


def make_rollout(env: ContinualAntMaze, num_envs: int, steps: int):
    maze_of_env = jnp.arange(num_envs) % env.num_mazes
    body = make_random_step(env, num_envs)

    @jax.jit
    def rollout(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset_to_maze)(jax.random.split(k_reset, num_envs), maze_of_env)

        (s, acc), _ = jax.lax.scan(body, (state, jnp.zeros(5)), jax.random.split(k_act, steps))
        return acc

    return rollout


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="1024,4096,16384,32768", help="comma-separated env counts")
    p.add_argument("--designs", default="none,nearest,union", help="wall layouts; 'none' is the baseline")
    p.add_argument("--union-sizes", default="", help="env counts for 'union' (default: --sizes)")
    p.add_argument("--steps", type=int, default=100, help="control steps per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--slots", type=int, default=2, help="M of the 'nearest' layout")
    p.add_argument("--iterations", type=int, default=1, help="Newton iterations")
    p.add_argument("--wall-rays", default="0", help="comma list of ray counts to time (nearest design)")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="env_throughput")
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    union_sizes = [int(s) for s in args.union_sizes.split(",")] if args.union_sizes else sizes
    designs = args.designs.split(",")
    rays = [int(r) for r in args.wall_rays.split(",")]
    from cdan_jax.config import PhysicsConfig
    from cdan_jax.env.scene import count_collision_pairs

    results = []
    for design in designs:
        for n_rays in (rays if design == "nearest" else [0]):
            cfg = EnvConfig(wall_mode=design, slots_per_sphere=args.slots, wall_rays=n_rays,
                            physics=PhysicsConfig(solver_iterations=args.iterations))
            env = ContinualAntMaze(config=cfg)
            for n in (union_sizes if design == "union" else sizes):
                fn = make_rollout(env, n, args.steps)
                compile_s, runs, acc = timed(fn, jax.random.PRNGKey(0), repeats=args.repeats)
                med = statistics.median(runs)
                total = n * args.steps
                row = {
                    "design": design, "wall_rays": n_rays, "num_envs": n,
                    "collision_pairs": count_collision_pairs(env.scene),
                    "control_steps_per_s": total / med,
                    "physics_steps_per_s": total * cfg.n_frames / med,
                    "run_s": runs, "compile_s": compile_s,
                    "nan_steps": float(acc[0]), "overflow_rate": float(acc[1]) / total,
                    "torso_in_wall_rate": float(acc[2]) / total, "episodes_ended": float(acc[3]),
                    "missed_contact_rate": float(acc[4]) / total,
                }
                results.append(row)
                print(f"{design:8s} rays={n_rays:2d} envs={n:6d} {row['control_steps_per_s']:12,.0f} ctrl steps/s "
                      f"(compile {compile_s:.0f}s) nan={row['nan_steps']:.0f} overflow={row['overflow_rate']:.2e} "
                      f"in_wall={row['torso_in_wall_rate']:.2e}", flush=True)
    base = {r["num_envs"]: r["control_steps_per_s"] for r in results if r["design"] == "none"}
    for r in results:
        if r["num_envs"] in base:
            r["ratio_vs_plain"] = r["control_steps_per_s"] / base[r["num_envs"]]
    print("\ndesign   rays   envs   ctrl steps/s   vs plain")
    for r in results:
        print(f"{r['design']:8s} {r['wall_rays']:4d} {r['num_envs']:6d} {r['control_steps_per_s']:14,.0f}   "
              f"{r.get('ratio_vs_plain', float('nan')):.3f}")
    write_result(args.name, {**environment_stamp(), "steps": args.steps, "repeats": args.repeats,
                             "results": results}, args.out_dir)


if __name__ == "__main__":
    main()
