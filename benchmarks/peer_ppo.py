"""brax's PPO against ours on the same CAM env, same device, same env count, in one process.

Both train the same two-stage schedule on the maze list (line, corner1), the same
env-step budget per stage, and are then scored by the same evaluation
(`cdan_jax.algo.evaluation.make_evaluate`: NSD per maze, 50 episodes from each start
cell, deterministic policy, 1000 steps) after each stage:

- stage 1: every new episode in `line`; stage 2: the `seen` schedule (uniform over
  line and corner1), as our trainer's default ``task_distribution="seen"`` does.
  brax's PPO gets the same schedule by two `ppo.train` calls, the second restoring
  the first one's networks and normaliser (``restore_params``; brax starts a fresh
  Adam state, ours keeps its own). Training brax on both mazes at once for the whole
  budget would hand it corner1 twice as long as ours, so the schedule is kept equal.
- ours: the fused trainer, ``algo="baseline"`` (PPO, no DE/SC: the trainer brax's PPO
  can be compared with), preset `gpu` (4096 envs x 100-step unrolls, 32 minibatches,
  4 epochs, lr 3e-4 decayed per stage).
- brax: `brax.training.agents.ppo.train` with brax's documented ant settings
  (`benchmarks._brax.BRAX_ANT_PPO`: unroll 5, batch 2048 x 32 minibatches, 4 updates,
  discount 0.97, reward scaling 10, entropy 1e-2, lr 3e-4, 4096 envs), through brax's
  own wrappers (`EnvConfig.brax_wrappers=True`). brax's evaluator is off
  (``run_evals=False``); ``num_evals=3`` splits each stage into two timed epochs so the
  second one's ``training/sps`` excludes compilation.
- the env is the same `EnvConfig` for both (the trainer's: nearest-slot walls, the
  trainer's reward with its healthy bonus, 1000-step episodes); brax's time limit is
  its EpisodeWrapper's 1000 steps.

Order: ours stage 1, brax stage 1, ours stage 2, brax stage 2 (a run cut short by a
time limit still holds a pair at equal steps). Steps/s: env steps of the training calls after the first (compiling) one over their
wall time, for each trainer; wall-clock totals with compiles are reported too.
The stage budget is rounded down to whole iterations of ours (num_envs x 100) and given
to brax as ``num_timesteps`` (brax rounds up to its own batches; both actual counts are
written). Each row is written to the JSON as soon as it exists.

    python benchmarks/peer_ppo.py                     # 2 x 19.66M steps, 4096 envs (GPU)
    python benchmarks/peer_ppo.py --stage-steps 9830400
    python benchmarks/peer_ppo.py --stage-steps 9830400 --ours-set lr_decay=false
    python benchmarks/peer_ppo.py --tiny --out-dir /tmp/peer   # CPU check, a few minutes
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import argparse
import dataclasses
import functools
import json
import time

import jax
import numpy as np

from benchmarks._brax import BRAX_ANT_PPO, brax_policy_fn, make_brax_env, train_brax_ppo
from benchmarks._common import environment_stamp, write_result
from cdan_jax.algo.evaluation import eval_to_dict, make_evaluate
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import ConfigError, apply_preset, parse_override
from cdan_jax.env import mazes as mazes_lib

MAZES = ("line", "corner1")
# seen schedule over the two mazes (our trainer's stage_weights("seen"))
STAGE_WEIGHTS = ([1.0, 0.0], [0.5, 0.5])


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--stage-steps", type=int, default=19_660_800,
                   help="env steps per stage (default: 48 iterations of 4096 x 100 = 60 brax batches)")
    p.add_argument("--eval-episodes", type=int, default=50, help="per maze")
    p.add_argument("--eval-steps", type=int, default=1000)
    p.add_argument("--only", default="ours,brax", help="which trainers to run")
    p.add_argument("--ours-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a TrainConfig setting of ours on top of the gpu preset (repeatable), e.g. "
                        "lr_decay=false; written to the JSON's ours_settings")
    p.add_argument("--tiny", action="store_true", help="CPU check: 32 envs, tiny nets and budgets")
    p.add_argument("--compile-cache", default="/tmp/cdan-peer-xla-cache",
                   help="XLA persistent cache dir ('' = off): brax's second stage reuses the first's programs")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="peer_ppo")
    args = p.parse_args(argv)
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    maze_list = [mazes_lib.resolve_maze(n) for n in MAZES]
    cfg = apply_preset("gpu")
    brax_kw = dict(BRAX_ANT_PPO, num_envs=args.num_envs, num_evals=3, run_evals=False)
    if args.tiny:
        cfg = cfg.replace(num_envs=32, unroll_length=10, num_minibatches=4, update_epochs=2,
                          hidden_sizes=(16, 16), episode_length=50, iterations_per_call=2,
                          buffer_insert=8, de_windows=4, replay_batch=4, buffer_capacity=64)
        from brax.training.agents.ppo import networks as ppo_networks

        brax_kw.update(num_envs=32, batch_size=32, num_minibatches=4, num_updates_per_batch=2,
                       episode_length=50, network_factory=functools.partial(
                           ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16, 16),
                           value_hidden_layer_sizes=(16, 16)))
        args.stage_steps, args.eval_episodes, args.eval_steps = 1280, 2, 30
    else:
        cfg = dataclasses.replace(cfg, num_envs=args.num_envs)
    try:
        overrides = dict(parse_override(t, flag="--ours-set") for t in args.ours_set)
    except ConfigError as e:  # one line, naming this benchmark's flag
        p.error(str(e))
    fixed = sorted(set(overrides) & {"algo", "seeds", "stage_steps", "eval_episodes", "eval_steps", "num_envs"})
    if fixed:  # the benchmark sets these for both trainers alike
        p.error(f"--ours-set cannot change {', '.join(fixed)}: use the benchmark's own flags")
    cfg = cfg.replace(**overrides)
    per_iter = cfg.num_envs * cfg.unroll_length
    iters = max(1, args.stage_steps // per_iter)
    stage_steps = iters * per_iter
    cfg = dataclasses.replace(cfg, algo="baseline", stage_steps=stage_steps, seeds=(0,),
                              eval_episodes=args.eval_episodes, eval_steps=args.eval_steps)
    out = {**environment_stamp(), "partial": True, "mazes": list(MAZES), "stage_weights": STAGE_WEIGHTS,
           "stage_steps": stage_steps, "num_envs": cfg.num_envs, "tiny": args.tiny,
           "ours_settings": {k: v for k, v in cfg.to_dict().items() if k not in ("run_dir",)},
           # as brax is called below: one call per stage of stage_steps, seeded with the stage index
           "brax_settings": {**{k: (v if isinstance(v, (int, float, str, bool)) else repr(v))
                                for k, v in brax_kw.items() if k not in ("num_timesteps", "seed")},
                             "num_timesteps": stage_steps, "seed": "the stage index (0, 1, ...)"},
           "rows": []}

    def emit(row):
        out["rows"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "nsd_per_maze"}), flush=True)
        write_result(args.name, out, args.out_dir)

    tr = Trainer(cfg, maze_list=maze_list)
    names = [m.name for m in tr.maze_list]
    evaluate_any = None  # one evaluation program for brax's policy (same env as ours)

    run_ours, run_brax = "ours" in args.only, "brax" in args.only
    ts = tr.init() if run_ours else None
    K = cfg.iterations_per_call
    ours_clean = [0, 0.0]  # env steps, seconds of the calls after the first (compiling) one
    ours_first = True
    brax_params, brax_total_steps, brax_clean = None, 0, []
    out["ours_total_wall_s"] = out["brax_total_wall_s"] = 0.0
    # stage by stage, ours then brax: a run cut short still holds a pair at equal steps
    for stage in range(2):
        if run_ours:
            it, t_stage = 0, time.perf_counter()
            while it < iters:
                active = min(K, iters - it)
                t0 = time.perf_counter()
                ts, m = tr.run_chunk(ts, tr.stage_data(stage, it, active))
                jax.block_until_ready(m)
                if not ours_first:
                    ours_clean[0] += active * per_iter
                    ours_clean[1] += time.perf_counter() - t0
                ours_first = False
                it += active
            train_s = time.perf_counter() - t_stage
            t0 = time.perf_counter()
            ev = jax.device_get(tr.evaluate(ts, jax.random.PRNGKey(100 + stage)))
            ev = jax.tree.map(lambda x: x[0], ev)  # the one seed
            d = eval_to_dict(ev, names)
            out["ours_total_wall_s"] += time.perf_counter() - t_stage
            emit({"trainer": "ours", "stage": stage + 1, "maze_weights": STAGE_WEIGHTS[stage],
                  "env_steps": (stage + 1) * stage_steps, "stage_train_wall_s": train_s,
                  "eval_wall_s": time.perf_counter() - t0,
                  "steps_per_s_excl_compile": ours_clean[0] / ours_clean[1] if ours_clean[1] else None,
                  "nsd_line": d["mazes"]["line"]["nsd_percent"], "nsd_corner1": d["mazes"]["corner1"]["nsd_percent"],
                  "nsd_mean": d["nsd_percent"], "episode_return_train": float(np.nanmean(m["episode/return"])),
                  "nsd_per_maze": d["mazes"]})
        if run_brax:
            t_stage = time.perf_counter()
            env = make_brax_env(maze_list, tr.env_config, maze_weights=STAGE_WEIGHTS[stage])
            make_policy, brax_params, info = train_brax_ppo(
                env, restore_params=brax_params, num_timesteps=stage_steps, seed=stage, **{
                    k: v for k, v in brax_kw.items() if k not in ("num_timesteps", "seed")})
            prog = info["progress"]
            brax_clean += [r["training/sps"] for r in prog[1:]]  # later epochs of a call: no compile
            if evaluate_any is None:
                evaluate_any = make_evaluate(tr.env, brax_policy_fn(make_policy), cfg.eval_episodes,
                                             cfg.eval_steps)
            t0 = time.perf_counter()
            ev = jax.device_get(evaluate_any(brax_params, jax.random.PRNGKey(100 + stage)))
            d = eval_to_dict(ev, names)
            brax_total_steps += prog[-1]["env_steps"]
            out["brax_total_wall_s"] += time.perf_counter() - t_stage
            emit({"trainer": "brax_ppo", "stage": stage + 1, "maze_weights": STAGE_WEIGHTS[stage],
                  "env_steps": brax_total_steps,
                  "stage_train_wall_s": info["total_s"], "eval_wall_s": time.perf_counter() - t0,
                  "steps_per_s_excl_compile": float(np.mean(brax_clean)) if brax_clean else None,
                  "epoch_sps": [r["training/sps"] for r in prog],
                  "nsd_line": d["mazes"]["line"]["nsd_percent"], "nsd_corner1": d["mazes"]["corner1"]["nsd_percent"],
                  "nsd_mean": d["nsd_percent"],
                  "train_loss": {k: prog[-1][k] for k in prog[-1] if k.startswith("training/") and "loss" in k},
                  "nsd_per_maze": d["mazes"]})

    ours = [r for r in out["rows"] if r["trainer"] == "ours"]
    brax = [r for r in out["rows"] if r["trainer"] == "brax_ppo"]
    if ours and brax and ours[-1]["steps_per_s_excl_compile"] and brax[-1]["steps_per_s_excl_compile"]:
        out["ours_vs_brax_steps_per_s"] = ours[-1]["steps_per_s_excl_compile"] / brax[-1]["steps_per_s_excl_compile"]
        out["ours_vs_brax_wall"] = out["brax_total_wall_s"] / out["ours_total_wall_s"]
        print(f"ours / brax steps/s: {out['ours_vs_brax_steps_per_s']:.3f}; "
              f"NSD line {ours[-1]['nsd_line']:.1f} vs {brax[-1]['nsd_line']:.1f}, "
              f"corner1 {ours[-1]['nsd_corner1']:.1f} vs {brax[-1]['nsd_corner1']:.1f}", flush=True)
    out["partial"] = False
    write_result(args.name, out, args.out_dir)


if __name__ == "__main__":
    main()
