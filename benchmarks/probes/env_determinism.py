"""Is the seven-maze env's rollout bit-for-bit repeatable on this device? (a noise-floor check)

Two training runs of the same config and seed on one H200 (issue 13's walls runs, at two commits
that differ only in a logged metric) logged different returns from the first iteration on,
before any update. This rolls the default env (the `gpu` preset's layout, N envs over the seven
mazes) for T control steps with random actions drawn from one key, twice in one process with
the same compiled program and inputs, and reports whether the two final states are identical and
how far apart they are (qpos, qvel, the summed reward). Run it once plainly and once with
``XLA_FLAGS=--xla_gpu_deterministic_ops=true`` to see whether XLA's deterministic mode removes a
difference; the JSON records the flags it ran under (`xla_flags`, from the shared stamp).

    python benchmarks/probes/env_determinism.py --envs 4096 --steps 200 --out /tmp/det.json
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
    """jit(key) -> (qpos [N, nq], qvel [N, nv], reward summed over the steps [N]) after `steps`
    control steps of uniform random actions, with the env's auto-reset."""
    maze_of_env = jnp.arange(num_envs) % env.num_mazes

    def one_step(carry, key):
        state, ret = carry
        a = jax.random.uniform(key, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
        state = jax.vmap(env.step)(state, a)
        return (state, ret + state.reward), None

    @jax.jit
    def rollout(key):
        k0, k1 = jax.random.split(key)
        state = jax.vmap(env.reset_to_maze)(jax.random.split(k0, num_envs), maze_of_env)
        (state, ret), _ = jax.lax.scan(one_step, (state, jnp.zeros(num_envs)), jax.random.split(k1, steps))
        return state.pipeline_state.qpos, state.pipeline_state.qvel, ret

    return rollout


def compare(a, b) -> dict:
    """Per field of two rollouts' outputs: identical or not, the max abs difference, and the
    share of envs that differ at all."""
    out = {}
    for name, x, y in zip(("qpos", "qvel", "return"), a, b):
        x, y = np.asarray(x), np.asarray(y)
        diff = np.abs(x.astype(np.float64) - y.astype(np.float64))
        per_env = diff.reshape(diff.shape[0], -1).max(axis=1)
        out[name] = {"identical": bool(np.array_equal(x, y)), "max_abs_diff": float(diff.max()),
                     "envs_differing": float((per_env > 0).mean())}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=4096)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    env = ContinualAntMaze(maze_list=mazes_lib.load_curriculum(mazes_lib.DEFAULT_CURRICULUM),
                           config=EnvConfig())
    rollout = make_rollout(env, args.envs, args.steps)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    first = jax.device_get(rollout(key))
    t1 = time.perf_counter()
    second = jax.device_get(rollout(key))
    t2 = time.perf_counter()
    res = {
        **environment_stamp(),  # its "xla_flags" says which of the two runs this is
        "envs": args.envs, "steps": args.steps, "seed": args.seed,
        "first_call_s": round(t1 - t0, 1), "second_call_s": round(t2 - t1, 1),
        "same_program_same_inputs": compare(first, second),
    }
    print(json.dumps(res, indent=1))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
