"""Where a control step of the walled CAM env spends its time, and what the wall options buy.

Each row times one *variant*, ``CONFIG:MODE``, over ``--steps`` control steps (5 physics
steps each) of ``--sizes`` envs, env i in maze i % 7, random actions, in this one
process; ``ratio_vs_plain`` divides by ``plain:step`` at the same env count (run it
first: the default list does). A row is written to the JSON as soon as it is timed.

CONFIG (an `EnvConfig`):
  plain          the plain ant, no walls (wall_mode none): the baseline
  nearest        today's default walls: 5 spheres x 2 private slots, refilled every control step
  foot1          the torso keeps 2 slots, each foot gets 1 (foot_slots=1): 6 wall pairs, not 10
  condim1        wall contacts frictionless (wall_condim=1): 1 constraint row per contact, not 4
  foot1_condim1  both
  slots1         every sphere 1 slot (slots_per_sphere=1)
  analytic       nearest with the analytic sphere-box collider (wall_collider=analytic): the same
                 contacts as MJX's general sphere-convex path, by a clamp to the box
  analytic_condim1  both that and frictionless walls
  analytic_condim1_foot1  and one slot per foot: the cheapest set; its rows report how often a
                 foot touched a wall box its one slot did not hold (``missed_contact_rate``)

MODE (what one control step runs):
  step           the env's full step (`env.step`: slot refill, 5 physics steps, reward,
                 observation, auto-reset) -- the number that matters
  physics        slot refill + 5 x mjx.step (no reward, observation or reset)
  fixed          5 x mjx.step with the slots filled once at the start (no refill): physics
                 minus `physics` is the refill's cost
  to_collision   5 x (kinematics, com_pos, collision): the collision pairs
  to_constraint  5 x mjx.fwd_position (kinematics ... collision, make_constraint): minus
                 to_collision is building the constraint rows; step minus this is mostly the solve
                 (both partial modes sum every output field after each physics step, so that XLA
                 cannot drop the work; that sum is part of their time)

Step rows also report NaN steps, slot overflows (a box within the margin that no slot
holds), steps with the torso centre inside a wall box, and, for layouts with one slot per foot,
missed contacts per env step (a sphere overlapping a wall box that none of its slots held:
``ContinualAntMaze.missed_contacts``; not checked, and reported 0, for two slots each, where
``overflow_rate`` covers the rarer third box).

    python benchmarks/env_profile.py --sizes 16384
    python benchmarks/env_profile.py --sizes 32 --steps 5 --repeats 1 --out-dir /tmp/prof   # CPU check
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import argparse
import dataclasses
import statistics

import jax
import jax.numpy as jnp
from mujoco import mjx

from benchmarks._common import environment_stamp, timed, write_result
from benchmarks.env_throughput import make_random_step
from cdan_jax.env.cam import ContinualAntMaze, EnvConfig
from cdan_jax.env.collide import analytic_sphere_box
from cdan_jax.env.scene import count_collision_pairs

CONFIGS = {
    "plain": dict(wall_mode="none"),
    "nearest": dict(),
    "foot1": dict(foot_slots=1),
    "condim1": dict(wall_condim=1),
    "foot1_condim1": dict(foot_slots=1, wall_condim=1),
    "slots1": dict(slots_per_sphere=1),
    "analytic": dict(wall_collider="analytic"),
    "analytic_condim1": dict(wall_collider="analytic", wall_condim=1),
    "analytic_condim1_foot1": dict(wall_collider="analytic", wall_condim=1, foot_slots=1),
}
MODES = ("step", "physics", "fixed", "to_collision", "to_constraint")
DEFAULT_VARIANTS = ("plain:step,nearest:step,analytic:step,analytic_condim1:step,analytic_condim1_foot1:step,"
                    "condim1:step,foot1:step,"
                    "foot1_condim1:step,nearest:fixed,"
                    "nearest:physics,plain:to_constraint,nearest:to_constraint,plain:to_collision,"
                    "nearest:to_collision,analytic:to_collision,slots1:step")


def _partial_physics(mode):
    if mode == "to_collision":
        def f(m, d):
            d = mjx.kinematics(m, d)
            d = mjx.com_pos(m, d)
            return mjx.collision(m, d)
        return f
    if mode == "to_constraint":
        return mjx.fwd_position
    return mjx.step


def make_rollout(env: ContinualAntMaze, num_envs: int, steps: int, mode: str):
    maze_of_env = jnp.arange(num_envs) % env.num_mazes
    n_frames = env.config.n_frames

    if mode == "step":  # the env's own step, with the same accounting as env_throughput.py
        body = make_random_step(env, num_envs)
    else:
        phys = _partial_physics(mode)

        def slots(mz, dd):  # only the refilled fields are per env (as inside env.step)
            m = env.model_for(mz, dd)[0]
            return m.geom_pos, m.geom_size

        partial = mode in ("to_collision", "to_constraint")

        def touch(x):  # partial modes: consume every output of every frame, or XLA drops the work
            return sum(jnp.sum(l.astype(jnp.float32)) for l in jax.tree.leaves(x)
                       if jnp.issubdtype(l.dtype, jnp.floating) and l.size)

        def one_env(gp, gs, d, a):
            model = env.mjx_model.tree_replace({"geom_pos": gp, "geom_size": gs})
            d = d.replace(ctrl=a)

            def frame(_, xc):
                x, c = xc
                with analytic_sphere_box(env.config.wall_collider == "analytic"):  # chosen while tracing
                    x = phys(model, x)
                return x, (c + touch(x) if partial else c)

            return jax.lax.fori_loop(0, n_frames, frame, (d, jnp.zeros(())))

        def body(carry, k):
            (d, models), acc = carry
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            if mode == "physics":  # refill every control step, as the env does
                models = jax.vmap(slots)(maze_of_env, d)
            d, c = jax.vmap(one_env)(*models, d, a)
            acc = acc + jnp.stack([jnp.isnan(d.qpos).any(-1).sum().astype(jnp.float32), 0.0, 0.0, c.sum(), 0.0])
            return ((d, models), acc), None

    @jax.jit
    def rollout(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset_to_maze)(jax.random.split(k_reset, num_envs), maze_of_env)
        if mode == "step":
            carry = state
        else:
            d = state.pipeline_state
            carry = (d, jax.vmap(slots)(maze_of_env, d))
        (_, acc), _ = jax.lax.scan(body, (carry, jnp.zeros(5)), jax.random.split(k_act, steps))
        return acc

    return rollout


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="16384")
    p.add_argument("--variants", default=DEFAULT_VARIANTS, help="CONFIG:MODE list (see above)")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="env_profile")
    args = p.parse_args(argv)
    variants = []
    for v in args.variants.split(","):
        cfg_name, _, mode = v.partition(":")
        mode = mode or "step"
        if cfg_name not in CONFIGS or mode not in MODES:
            p.error(f"unknown variant {v!r}: CONFIG in {sorted(CONFIGS)}, MODE in {MODES}")
        variants.append((cfg_name, mode))
    sizes = [int(s) for s in args.sizes.split(",")]
    envs = {}
    rows = []
    out = {**environment_stamp(), "partial": True, "steps": args.steps, "repeats": args.repeats, "results": rows}
    for n in sizes:
        for cfg_name, mode in variants:
            if cfg_name not in envs:
                envs[cfg_name] = ContinualAntMaze(config=dataclasses.replace(EnvConfig(), **CONFIGS[cfg_name]))
            env = envs[cfg_name]
            try:
                compile_s, runs, acc = timed(make_rollout(env, n, args.steps, mode), jax.random.PRNGKey(0),
                                             repeats=args.repeats)
            except Exception as e:  # keep going: one failed variant must not lose the others
                rows.append({"variant": f"{cfg_name}:{mode}", "num_envs": n, "error": f"{type(e).__name__}: {e}"[:500]})
                print(f"{cfg_name}:{mode} envs={n} FAILED {e}", flush=True)
                write_result(args.name, out, args.out_dir)
                continue
            med = statistics.median(runs)
            total = n * args.steps
            row = {"variant": f"{cfg_name}:{mode}", "config": cfg_name, "mode": mode, "num_envs": n,
                   "env_config": CONFIGS[cfg_name], "collision_pairs": count_collision_pairs(env.scene),
                   "control_steps_per_s": total / med, "run_s": runs, "compile_s": compile_s,
                   "nan_steps": float(acc[0])}
            if mode == "step":
                row.update(overflow_rate=float(acc[1]) / total, torso_in_wall_rate=float(acc[2]) / total,
                           episodes_ended=float(acc[3]), missed_contact_rate=float(acc[4]) / total)
            rows.append(row)
            base = next((r for r in rows if r.get("variant") == "plain:step" and r["num_envs"] == n), None)
            for r in rows:  # the plain row itself (1.0), and rows measured before it at this size
                if base is not None and r["num_envs"] == n and "control_steps_per_s" in r:
                    r["ratio_vs_plain"] = r["control_steps_per_s"] / base["control_steps_per_s"]
            print(f"{row['variant']:22s} envs={n:6d} pairs={row['collision_pairs']:3d} "
                  f"{row['control_steps_per_s']:13,.0f} ctrl steps/s  x{row.get('ratio_vs_plain', float('nan')):.3f} "
                  f"of plain (compile {compile_s:.0f}s) nan={row['nan_steps']:.0f} "
                  f"overflow={row.get('overflow_rate', 0):.2e} in_wall={row.get('torso_in_wall_rate', 0):.2e} "
                  f"missed={row.get('missed_contact_rate', 0):.2e}",
                  flush=True)
            write_result(args.name, out, args.out_dir)
    out["partial"] = False
    write_result(args.name, out, args.out_dir)


if __name__ == "__main__":
    main()
