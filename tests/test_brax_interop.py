"""brax's own PPO (`brax.training.agents.ppo.train`) trains on ``continual_ant_maze`` through
brax's wrappers (Vmap, Episode, AutoReset), on a one-maze and a two-maze env.

Tiny sizes: 8 envs, unroll 5, a few thousand env steps; brax's evaluator is skipped
(``run_evals=False``) so only the reset and the training epoch compile.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._brax import brax_policy_fn, make_brax_env, train_brax_ppo  # noqa: E402
from cdan_jax.env.cam import ContinualAntMaze, EnvConfig  # noqa: E402

TINY = dict(num_timesteps=2400, num_evals=1, run_evals=False, episode_length=40, num_envs=8,
            batch_size=8, num_minibatches=4, unroll_length=5, num_updates_per_batch=2, seed=0,
            network_factory=None)


def _tiny_kwargs():
    import functools

    from brax.training.agents.ppo import networks as ppo_networks

    kw = dict(TINY)
    kw["network_factory"] = functools.partial(
        ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16, 16), value_hidden_layer_sizes=(16, 16))
    return kw


def test_env_mode_for_brax_wrappers():
    """brax_wrappers=True: no own auto-reset or time limit, steps left to brax's EpisodeWrapper."""
    cfg = EnvConfig(brax_wrappers=True)
    assert cfg.auto_reset is False and cfg.episode_length == 0
    assert EnvConfig().auto_reset is True and EnvConfig().episode_length == 1000  # default unchanged


# one maze list for both runs, so the one-maze run (every env in line) and the two-maze run
# compile the same training program (the weights enter only the reset); XLA's persistent
# cache (tests/conftest.py) then compiles it once
MAZES = ["line", "corner1"]


@pytest.mark.parametrize("weights", [[1.0, 0.0], [0.5, 0.5]], ids=["one-maze", "two-mazes"])
def test_brax_ppo_trains_on_cam(weights):
    env = make_brax_env(MAZES, EnvConfig(), maze_weights=weights)  # the trainer's env settings
    assert isinstance(env, ContinualAntMaze) and env.num_mazes == 2
    rows = []
    make_policy, params, info = train_brax_ppo(env, progress=rows.append, **_tiny_kwargs())
    assert rows, "brax's progress_fn was never called"
    last = rows[-1]
    assert last["env_steps"] >= TINY["num_timesteps"]
    for k in ("training/sps", "training/policy_loss", "training/v_loss", "training/entropy_loss"):
        assert k in last and np.isfinite(last[k]), (k, last.get(k))
    assert last["training/sps"] > 0
    normalizer, policy_params, value_params = params
    assert normalizer.mean.shape == (env.observation_size,)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))
    obs = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 4)).obs
    act = jax.jit(brax_policy_fn(make_policy))(params, obs, jax.random.PRNGKey(2))
    assert act.shape == (4, env.action_size) and bool(jnp.all(jnp.isfinite(act)))
    assert bool(jnp.all(jnp.abs(act) <= 1.0))


def test_brax_wrappers_count_steps_and_restore_distance():
    """brax's AutoResetWrapper swaps the physics state back to the first one but not the env's
    info: the first progress reward after a reset must be measured from the restored pose, not
    from where the ended episode stopped (2 m closer to the goal here)."""
    from brax.envs.wrappers import training as wrappers

    env = make_brax_env(MAZES, maze_weights=[1.0, 0.0])
    wrapped = wrappers.wrap(env, episode_length=3)
    # jitted, as brax's trainers do: an eager reset dispatches MJX op by op (about 15 s on a CPU), and
    # its outputs, not committed to a device, make the jitted step compile again on its second call
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    goal = (env.tables.goal_lo[0] + env.tables.goal_hi[0]) / 2
    towards = (goal - env.tables.start_xy[0]) / np.linalg.norm(goal - env.tables.start_xy[0])
    ps = state.pipeline_state
    state = state.replace(pipeline_state=ps.replace(qpos=ps.qpos.at[:, :2].add(2.0 * towards)))
    maze0 = np.asarray(state.info["maze_index"])
    step = jax.jit(wrapped.step)
    zero = jnp.zeros((2, env.action_size))
    for t in range(1, 4):
        state = step(state, zero)
        # brax's EpisodeWrapper counts one step per control step (the env adds none) and
        # ends the episode at its own time limit (the env has none)
        np.testing.assert_array_equal(np.asarray(state.info["steps"]), [t, t])
        assert (np.asarray(state.done) == (t == 3)).all(), t
    np.testing.assert_array_equal(np.asarray(state.info["truncation"]), [1, 1])
    d_end = np.asarray(state.metrics["distance"])
    start_d = float(env.start_distance[0])
    assert (d_end < start_d - 1.5).all()  # the episode ended about 2 m closer
    state = step(state, zero)  # first step of the new episode, from the restored start pose
    assert np.abs(np.asarray(state.metrics["distance"]) - start_d).max() < 0.5
    assert np.abs(np.asarray(state.metrics["reward/progress"])).max() < 0.2 * env.config.progress_scale
    np.testing.assert_array_equal(np.asarray(state.info["maze_index"]), maze0)  # each env keeps its maze
    assert step._cache_size() == 1


def test_peer_benchmark_refuses_overrides_it_sets_for_both(capsys):
    """`peer_ppo.py --ours-set` takes any TrainConfig field but those the benchmark fixes for both
    trainers (the algo, seeds, budget, env count, evaluation): it stops before building anything."""
    from benchmarks import peer_ppo

    with pytest.raises(SystemExit):
        peer_ppo.main(["--compile-cache", "", "--ours-set", "lr_decay=false", "--ours-set", "algo=de"])
    assert "--ours-set cannot change algo" in capsys.readouterr().err


def test_peer_benchmark_names_its_flag_for_an_unknown_field(capsys):
    from benchmarks import peer_ppo

    with pytest.raises(SystemExit):
        peer_ppo.main(["--compile-cache", "", "--ours-set", "no_such_field=1"])
    err = capsys.readouterr().err
    assert "--ours-set expects FIELD=VALUE" in err and "Traceback" not in err
