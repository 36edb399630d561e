"""brax's own PPO trainer (`brax.training.agents.ppo.train`) on the CAM env, through brax's wrappers.

Shared by `benchmarks/peer_ppo.py` and `tests/test_brax_interop.py`. The env comes
from brax's registry (`cdan_jax.env.cam.register()`, then
``envs.get_environment("continual_ant_maze", brax_wrappers=True, ...)``); `ppo.train`
wraps it itself with `brax.envs.training.wrap` (VmapWrapper, EpisodeWrapper with the
time limit, AutoResetWrapper). `jax.device_put_replicated`, which brax 0.14 calls and
jax 0.10 / 0.11 no longer have, comes from `cdan_jax.compat`.

brax's AutoResetWrapper resets a finished env to the physics state and observation of
its first reset, so each env keeps the maze (and context) it drew at the start for the
whole `ppo.train` call; with several mazes the batch is spread over them by the env's
``maze_weights``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax

from cdan_jax.compat import ensure_device_put_replicated

# brax's documented ant settings (brax's training colab / README table): the same
# numbers `train_throughput.py --brax` used on brax's own ant.
BRAX_ANT_PPO = dict(
    num_timesteps=50_000_000, num_evals=10, reward_scaling=10, episode_length=1000,
    normalize_observations=True, action_repeat=1, unroll_length=5, num_minibatches=32,
    num_updates_per_batch=4, discounting=0.97, learning_rate=3e-4, entropy_cost=1e-2,
    num_envs=4096, batch_size=2048, seed=1,
)


def make_brax_env(maze_list: Sequence, env_config=None, maze_weights=None):
    """The CAM env from brax's registry, in the mode brax's wrappers need (``brax_wrappers=True``)."""
    from brax import envs

    from cdan_jax.env import cam as env_lib

    env_lib.register()
    cfg = dataclasses.replace(env_config or env_lib.EnvConfig(), brax_wrappers=True)
    return envs.get_environment("continual_ant_maze", maze_list=list(maze_list), config=cfg,
                                maze_weights=maze_weights)


def train_brax_ppo(env, restore_params=None, progress=None, **overrides):
    """`ppo.train` with brax's ant settings, `overrides` on top.

    Returns (make_policy, params, info): info holds the progress rows (env step, wall time
    since the call began, the metrics brax reported), the total wall time and the settings.
    """
    ensure_device_put_replicated()
    from brax.training.agents.ppo import train as ppo

    kw = {**BRAX_ANT_PPO, **overrides}
    rows = []
    t0 = time.perf_counter()

    def progress_fn(step, metrics):
        row = {"env_steps": int(step), "wall_s": time.perf_counter() - t0,
               **{k: float(v) for k, v in metrics.items() if jax.numpy.ndim(v) == 0}}
        rows.append(row)
        if progress is not None:
            progress(row)

    make_policy, params, _ = ppo.train(environment=env, progress_fn=progress_fn,
                                       restore_params=restore_params, **kw)
    return make_policy, params, {"progress": rows, "total_s": time.perf_counter() - t0, "settings": kw}


def brax_policy_fn(make_policy):
    """``policy_fn(params, obs, key) -> action`` for `cdan_jax.algo.evaluation.make_evaluate`:
    brax's deterministic policy (the Gaussian's mode through tanh)."""

    def policy_fn(params, obs, key):
        return make_policy(params, deterministic=True)(obs, key)[0]

    return policy_fn
