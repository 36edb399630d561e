"""Env steps per second of full training against env-only rollouts, in one process on one device.

For each env count: `env-only` (the trainer's own vmapped CAM env, random actions,
the same unroll, no learning) and the fused trainer in each `--algos` mode
(rollout + GAE + PPO, plus the discriminator, DE and self-correction for the
CDAN modes; their R replay envs are overhead, not counted as steps). Speeds are
training env steps (num_envs x unroll_length per iteration) over wall time of
`--calls` timed calls of `iterations_per_call` iterations each, after one
compile call; the ratio column is against env-only at the same env count.

`--brax` adds brax's own PPO trainer on brax's `ant` (mjx backend; `cdan_jax.compat`'s shim
restores `jax.device_put_replicated`, removed in jax 0.11) and our trainer on the
plain ant (`--wall-mode none`, one open maze) at the same env count, epochs and
minibatches. The two differ in env (brax's ant obs/reward vs CAM's) and in batch
layout (brax: unroll 5, batch 2048 x 32 minibatches; ours: unroll 100), so that
row is a reference point, not a like-for-like race.

`--seed-counts 1,2,4,8` adds seeds vmapped in one program (the trainer's ``seeds``), each
seed with ``--seed-envs`` envs (default 4096): total env steps/s over all seeds, per seed,
and against one seed; each row is written as soon as it is timed.

    python benchmarks/train_throughput.py --sizes 4096,16384 --algos baseline,de+sc --brax
    python benchmarks/train_throughput.py --sizes '' --seed-counts 1,2,4,8 --iterations-per-call 2
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import environment_stamp, write_result
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import apply_preset


def time_trainer(cfg, calls: int, maze_list=None) -> dict:
    tr = Trainer(cfg, maze_list=maze_list)
    ts = tr.init()
    stage = tr.stage_data(min(3, tr.num_stages - 1))  # a middle stage: several mazes in the batch
    t0 = time.perf_counter()
    ts, m = tr.run_chunk(ts, stage)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(calls):
        ts, m = tr.run_chunk(ts, stage)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    steps = calls * cfg.iterations_per_call * cfg.steps_per_iteration * len(cfg.seeds)  # all seeds
    return {"env_steps_per_s": steps / dt, "compile_s": compile_s, "timed_s": dt, "env_steps": steps,
            "nan_steps": float(jnp.sum(m["env/nan_steps"])),
            "episode_return": float(jnp.nanmean(m["episode/return"]))}, tr


def time_env_only(tr: Trainer, calls: int) -> dict:
    cfg = tr.config
    rollout = tr.make_env_only_rollout()
    ts = tr.init()
    state = jax.tree.map(lambda x: x[0], ts.env_state)

    @jax.jit
    def many(state, key):
        def body(s, k):
            s, r = rollout(s, k)
            return s, r.mean()
        return jax.lax.scan(body, state, jax.random.split(key, cfg.iterations_per_call))

    t0 = time.perf_counter()
    state, r = many(state, jax.random.PRNGKey(0))
    jax.block_until_ready(r)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(calls):
        state, r = many(state, jax.random.PRNGKey(i + 1))
    jax.block_until_ready(r)
    dt = time.perf_counter() - t0
    steps = calls * cfg.iterations_per_call * cfg.steps_per_iteration
    return {"env_steps_per_s": steps / dt, "compile_s": compile_s, "timed_s": dt, "env_steps": steps}


def run_brax_ppo(num_envs: int, num_timesteps: int) -> dict:
    """brax's PPO on brax's ant (its documented ant settings). ``env_steps_per_s_after_first_eval`` is
    brax's own ``training/sps`` of the epochs after the first (which holds the compile): training
    only. ``env_steps_per_s_incl_eval`` is the older figure, the steps between the first and the
    last progress call over their wall time, which also counts the evaluation run between them."""
    from cdan_jax.compat import ensure_device_put_replicated

    ensure_device_put_replicated()  # removed from jax; brax 0.14's PPO still calls it
    from brax import envs
    from brax.training.agents.ppo import train as ppo

    env = envs.get_environment("ant", backend="mjx")
    times = []

    def progress(step, metrics):
        times.append((step, time.perf_counter(), float(metrics.get("eval/episode_reward", float("nan"))),
                      float(metrics.get("training/sps", float("nan")))))

    t0 = time.perf_counter()
    ppo.train(environment=env, num_timesteps=num_timesteps, num_evals=3, reward_scaling=10,
              episode_length=1000, normalize_observations=True, action_repeat=1, unroll_length=5,
              num_minibatches=32, num_updates_per_batch=4, discounting=0.97, learning_rate=3e-4,
              entropy_cost=1e-2, num_envs=num_envs, batch_size=2048, seed=0, progress_fn=progress)
    total = time.perf_counter() - t0
    (s1, t1, _, _), (s2, t2, r2, _) = times[1], times[-1]
    # progress calls: step 0 (the first evaluation), then one per epoch; epoch 1 holds the compile
    later = [sps for _, _, _, sps in times[2:] if np.isfinite(sps)]
    return {"env_steps_per_s_after_first_eval": float(np.mean(later)) if later else None,
            "env_steps_per_s_incl_eval": (s2 - s1) / (t2 - t1), "total_s": total,
            "num_timesteps": num_timesteps, "final_eval_return": r2,
            "settings": "unroll 5, batch 2048, 32 minibatches, 4 updates/batch (brax's ant settings)"}


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="4096,16384")
    p.add_argument("--algos", default="baseline,de+sc")
    p.add_argument("--preset", default="gpu")
    p.add_argument("--iterations-per-call", type=int, default=4)
    p.add_argument("--calls", type=int, default=2)
    p.add_argument("--brax", action="store_true")
    p.add_argument("--brax-envs", type=int, default=4096)
    p.add_argument("--brax-steps", type=int, default=10_000_000)
    p.add_argument("--seed-counts", default="", help="e.g. 1,2,4,8: seeds vmapped in one program")
    p.add_argument("--seed-envs", type=int, default=4096, help="envs per seed for --seed-counts")
    p.add_argument("--seed-algo", default="baseline")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="train_throughput")
    args = p.parse_args(argv)
    base = dataclasses.replace(apply_preset(args.preset), iterations_per_call=args.iterations_per_call)
    rows, seed_rows, brax_rows = [], [], {}

    def save(partial: bool) -> None:  # every write is whole: metadata, `partial` and every row so far
        write_result(args.name, {**environment_stamp(), "partial": partial, "preset": args.preset,
                                 "unroll_length": base.unroll_length, "iterations_per_call": args.iterations_per_call,
                                 "calls": args.calls, "results": rows, "brax_comparison": brax_rows,
                                 "seed_scaling": seed_rows}, args.out_dir)

    for n in [int(s) for s in args.sizes.split(",") if s]:  # --sizes '' runs only the --brax rows
        env_row = None
        for algo in args.algos.split(","):
            cfg = dataclasses.replace(base, algo=algo, num_envs=n, stage_steps=10 * n * base.unroll_length)
            r, tr = time_trainer(cfg, args.calls)
            if env_row is None:
                env_row = {"mode": "env-only", "num_envs": n, **time_env_only(tr, args.calls)}
                rows.append(env_row)
                print(f"env-only  envs={n:6d} {env_row['env_steps_per_s']:12,.0f} steps/s", flush=True)
            r.update(mode=algo, num_envs=n, ratio_vs_env_only=r["env_steps_per_s"] / env_row["env_steps_per_s"])
            rows.append(r)
            b = next((x for x in rows if x["mode"] == "baseline" and x["num_envs"] == n), None)
            for x in rows:  # same process, same size; in every write, so a cut-off run keeps them
                if b is not None and x["num_envs"] == n and x["mode"] not in ("baseline", "env-only"):
                    x["ratio_vs_baseline"] = x["env_steps_per_s"] / b["env_steps_per_s"]
            save(partial=True)
            print(f"{algo:9s} envs={n:6d} {r['env_steps_per_s']:12,.0f} steps/s  x{r['ratio_vs_env_only']:.3f} "
                  f"of env-only (compile {r['compile_s']:.0f}s)", flush=True)
    for n_seeds in [int(s) for s in args.seed_counts.split(",") if s]:
        cfg = dataclasses.replace(base, algo=args.seed_algo, num_envs=args.seed_envs, seeds=tuple(range(n_seeds)),
                                  stage_steps=10 * args.seed_envs * base.unroll_length)
        try:
            r, _ = time_trainer(cfg, args.calls)
        except Exception as e:  # e.g. out of memory at 8 seeds: keep the rows so far
            r = {"error": f"{type(e).__name__}: {str(e)[:500]}"}
        r.update(mode=f"seeds-{args.seed_algo}", seeds=n_seeds, envs_per_seed=args.seed_envs)
        if "env_steps_per_s" in r:
            r["env_steps_per_s_per_seed"] = r["env_steps_per_s"] / n_seeds
            one = next((x for x in seed_rows if x["seeds"] == 1 and "env_steps_per_s" in x), None)
            if one:
                r["speedup_vs_1_seed"] = r["env_steps_per_s"] / one["env_steps_per_s"]
            print(f"seeds={n_seeds} x {args.seed_envs} envs: {r['env_steps_per_s']:12,.0f} env steps/s total, "
                  f"{r['env_steps_per_s_per_seed']:10,.0f} per seed (compile {r['compile_s']:.0f}s)", flush=True)
        else:
            print(f"seeds={n_seeds}: {r['error']}", flush=True)
        seed_rows.append(r)
        save(partial=True)
    if args.brax:
        from cdan_jax.env import mazes as mazes_lib

        open_room = mazes_lib.parse_maze("#####\n#S..#\n#...#\n#..G#\n#####", name="open")
        cfg = base.replace(algo="baseline", num_envs=args.brax_envs, wall_mode="none",
                           stage_steps=10 * args.brax_envs * base.unroll_length)
        ours, _ = time_trainer(cfg, args.calls, maze_list=[open_room])
        brax_rows["ours_plain_ant"] = ours
        save(partial=True)
        print(f"ours (plain ant, {args.brax_envs} envs): {ours['env_steps_per_s']:,.0f} steps/s", flush=True)
        try:
            brax_rows["brax_ppo_ant"] = run_brax_ppo(args.brax_envs, args.brax_steps)
            print(f"brax PPO (ant, {args.brax_envs} envs): "
                  f"{brax_rows['brax_ppo_ant']['env_steps_per_s_after_first_eval'] or float('nan'):,.0f} steps/s",
                  flush=True)
        except Exception as e:  # record, don't lose the rows above
            brax_rows["brax_ppo_ant"] = {"error": f"{type(e).__name__}: {e}"}
            print(f"brax PPO failed: {e}", flush=True)
    print("\nmode       envs     env steps/s   vs env-only")
    for r in rows:
        print(f"{r['mode']:9s} {r['num_envs']:6d} {r['env_steps_per_s']:14,.0f}   {r.get('ratio_vs_env_only', 1.0):.3f}")
    save(partial=False)


if __name__ == "__main__":
    main()
