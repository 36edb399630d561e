"""cdan_jax.algo.evaluation: SD / NSD arithmetic and the batched evaluation rollout."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdan_jax.env import mazes as mazes_lib
from cdan_jax.env.cam import ContinualAntMaze
from cdan_jax.algo.evaluation import (
    EvalResult,
    eval_to_dict,
    make_evaluate,
    normalized_shortened_distance,
    shortened_distance,
)

N_EPS, MAX_STEPS, RECORD = 2, 20, 10


def test_sd_nsd_hand_numbers():
    start = np.array([16.0, 16.0, 32.0, 24.0])
    end = np.array([4.0, 16.0, 0.0, 30.0])
    np.testing.assert_allclose(shortened_distance(start, end), [12.0, 0.0, 32.0, -6.0])
    np.testing.assert_allclose(normalized_shortened_distance(start, end), [0.75, 0.0, 1.0, -0.25])
    # jnp works the same and stays a jax array
    out = normalized_shortened_distance(jnp.asarray(start), jnp.asarray(end))
    assert isinstance(out, jax.Array)
    np.testing.assert_allclose(np.asarray(out), [0.75, 0.0, 1.0, -0.25])
    # Table 1's DE+SC row, line: 6.64 of 8 units shortened is 83 % of the way
    assert normalized_shortened_distance(16.0, 16.0 - 2 * 6.64) == pytest.approx(0.83)


def test_nsd_percent_is_mean_over_mazes():
    z = jnp.zeros(3)
    r = EvalResult(sd_m=z, sd_units=z, nsd=jnp.array([0.5, 1.0, 0.0]), success_rate=z, fall_rate=z,
                   mean_return=z, mean_length=z, start_distance_m=z, trajectories=jnp.zeros((3, 1, 1, 2)),
                   final_xy=jnp.zeros((3, 1, 2)), lengths=jnp.zeros((3, 1), jnp.int32))
    assert float(r.nsd_percent) == pytest.approx(50.0)


class TeleportAntMaze(ContinualAntMaze):
    """Test env: an action whose first entry is > 0.5 moves the torso to the goal cell's centre
    (then steps with zero action); any other action steps the real env unchanged."""

    def step_no_reset(self, state, action):
        jump = action[0] > 0.5
        data = state.pipeline_state
        maze = state.info["maze_index"]
        goal = (self._goal_lo[maze] + self._goal_hi[maze]) / 2
        qpos = data.qpos.at[:2].set(jnp.where(jump, goal, data.qpos[:2]))
        qvel = jnp.where(jump, jnp.zeros_like(data.qvel), data.qvel)
        state = state.replace(pipeline_state=data.replace(qpos=qpos, qvel=qvel))
        return super().step_no_reset(state, jnp.where(jump, 0.0, action))


@pytest.fixture(scope="module")
def evaluation():
    """One compiled evaluate on line + corner1: ``evaluate(a, key, layout=-1)``. The action is the
    constant ``a`` (0: stand, 1: teleport), or with ``a`` of shape [2] the entry of the env's context
    (``a[c]`` in the context of maze c). ``layout`` is always passed traced: one program for all."""
    env = TeleportAntMaze(maze_list=[mazes_lib.resolve_maze("line"), mazes_lib.resolve_maze("corner1")])
    return env, _evaluation(env)


def _evaluation(env, **kw):
    """`make_evaluate` with the fixture's policy, called as ``evaluate(a, key, layout=-1)``."""
    lo = env.disc_observation_size  # the context's one-hot follows the physical observation

    def policy(params, obs, key):
        del key
        level = obs[:, lo:lo + env.num_mazes] @ params  # [B] params[context's maze]
        return jnp.broadcast_to(level[:, None], (obs.shape[0], env.action_size))

    program = make_evaluate(env, policy, episodes_per_maze=N_EPS, max_steps=MAX_STEPS, record_every=RECORD, **kw)

    def evaluate(a, key, layout=-1):
        return program(jnp.broadcast_to(jnp.float32(a), (env.num_mazes,)), key, jnp.int32(layout))

    return evaluate


def test_evaluate_standing_ant(evaluation):
    env, evaluate = evaluation
    res = evaluate(jnp.float32(0.0), jax.random.PRNGKey(0))
    n, t_rec = env.num_mazes, MAX_STEPS // RECORD + 1
    assert res.trajectories.shape == (n, N_EPS, t_rec, 2)
    assert res.final_xy.shape == (n, N_EPS, 2) and res.lengths.shape == (n, N_EPS)
    for f in ("sd_m", "sd_units", "nsd", "success_rate", "mean_return", "mean_length"):
        assert getattr(res, f).shape == (n,), f
    start = np.asarray(env.tables.start_xy)
    # every episode starts at its maze's start cell centre; a standing ant stays near it
    np.testing.assert_allclose(np.asarray(res.trajectories[:, :, 0]), np.broadcast_to(start[:, None], (n, N_EPS, 2)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(res.trajectories[:, :, -1]), np.asarray(res.final_xy))
    assert (np.abs(np.asarray(res.nsd)) < 0.05).all(), res.nsd
    assert abs(float(res.nsd_percent)) < 5.0
    np.testing.assert_array_equal(np.asarray(res.lengths), MAX_STEPS)  # nothing ended
    np.testing.assert_array_equal(np.asarray(res.success_rate), 0.0)
    np.testing.assert_allclose(np.asarray(res.sd_units), np.asarray(res.sd_m) / 2)
    np.testing.assert_allclose(np.asarray(res.start_distance_m), [16.0, 16.0])
    assert np.isfinite(np.asarray(res.mean_return)).all()
    # the two episodes of a maze have different random poses
    assert not np.allclose(np.asarray(res.final_xy[:, 0]), np.asarray(res.final_xy[:, 1]), atol=1e-6)
    # same key, same result
    res2 = evaluate(jnp.float32(0.0), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(res2.final_xy), np.asarray(res.final_xy))

    d = eval_to_dict(res, env.maze_list)
    json.dumps(d)
    assert set(d["mazes"]) == {"line", "corner1"}
    assert "trajectories" not in json.dumps(d)
    assert d["nsd_percent"] == pytest.approx(float(res.nsd_percent), abs=1e-4)
    assert d["mazes"]["line"]["start_distance_units"] == pytest.approx(8.0)


def test_evaluate_teleport_to_goal(evaluation):
    """Episodes that reach the goal on step 1 end there: NSD 1, frozen trajectory, length 1."""
    env, evaluate = evaluation
    res = evaluate(jnp.float32(1.0), jax.random.PRNGKey(1))
    cfg = env.config
    goal = (np.asarray(env.tables.goal_lo) + np.asarray(env.tables.goal_hi)) / 2
    np.testing.assert_array_equal(np.asarray(res.lengths), 1)
    np.testing.assert_array_equal(np.asarray(res.success_rate), 1.0)
    np.testing.assert_allclose(np.asarray(res.final_xy), np.broadcast_to(goal[:, None], (2, N_EPS, 2)), atol=0.1)
    # frozen after the first done: every later recorded point is the end position
    traj = np.asarray(res.trajectories)
    np.testing.assert_array_equal(traj[:, :, 1:], np.broadcast_to(np.asarray(res.final_xy)[:, :, None], traj[:, :, 1:].shape))
    assert (np.asarray(res.nsd) > 0.98).all(), res.nsd
    np.testing.assert_allclose(np.asarray(res.sd_units), 8.0, atol=0.2)
    # one step of return: progress over the whole start distance, time penalty, goal bonus, the
    # healthy bonus of an upright torso
    expected = (cfg.progress_scale * np.asarray(env.start_distance) - cfg.time_penalty + cfg.goal_bonus
                + cfg.healthy_reward)
    np.testing.assert_allclose(np.asarray(res.mean_return), expected, rtol=0.01)
    d = eval_to_dict(res, [m.name for m in env.maze_list])
    assert d["nsd_percent"] > 98.0 and d["mean_success_rate"] == 1.0


def test_open_room_layout_keeps_each_envs_context(evaluation):
    """``layout`` j (the diversity rollout's open room): every env starts in maze j, and env b keeps
    the context of maze b // N. Here only the context of corner1 teleports, to the goal of the maze
    the env stands in, so each group's outcome shows both its maze and its context."""
    env, evaluate = evaluation
    a = jnp.array([0.0, 1.0])  # stand in the context of line, teleport in that of corner1
    start = np.asarray(env.tables.start_xy)  # [2, 2]
    goal = (np.asarray(env.tables.goal_lo) + np.asarray(env.tables.goal_hi)) / 2
    for layout in (-1, 0, 1):
        res = evaluate(a, jax.random.PRNGKey(2), layout)
        maze = [0, 1] if layout < 0 else [layout, layout]  # the maze each context's group stands in
        np.testing.assert_allclose(np.asarray(res.trajectories[:, :, 0]), np.broadcast_to(start[maze][:, None], (2, N_EPS, 2)),
                                   atol=1e-5, err_msg=str(layout))
        np.testing.assert_array_equal(np.asarray(res.lengths), [[MAX_STEPS] * N_EPS, [1] * N_EPS])
        np.testing.assert_allclose(np.asarray(res.final_xy[1]), np.broadcast_to(goal[maze[1]], (N_EPS, 2)), atol=0.1)
        np.testing.assert_array_equal(np.asarray(res.success_rate), [0.0, 1.0])
        assert abs(float(res.nsd[0])) < 0.05 and float(res.nsd[1]) > 0.98, (layout, res.nsd)


def test_recorded_qpos_is_what_the_evaluation_stepped(evaluation):
    """``record_qpos=True`` (the report's video renders these states) changes no number, and its
    states are the loop's own: the recorded trajectory every RECORD steps, the end position at the
    episode's length, and that position's distance gives the NSD the evaluation reports."""
    env, evaluate = evaluation
    evaluate_qpos = _evaluation(env, record_qpos=True)
    n, nq = env.num_mazes, int(env.mj_model.nq)
    maze = np.repeat(np.arange(n), N_EPS)
    for action, seed, length in ((0.0, 0, MAX_STEPS), (1.0, 1, 1)):  # standing: never done; teleport: done at once
        plain = evaluate(action, jax.random.PRNGKey(seed))
        res = evaluate_qpos(action, jax.random.PRNGKey(seed))
        assert plain.qpos is None
        q = np.asarray(res.qpos)
        assert q.shape == (n, N_EPS, MAX_STEPS + 1, nq)
        for f in ("sd_m", "nsd", "success_rate", "mean_return", "trajectories", "final_xy", "lengths"):
            np.testing.assert_array_equal(np.asarray(getattr(res, f)), np.asarray(getattr(plain, f)), err_msg=f)
        np.testing.assert_array_equal(q[:, :, ::RECORD, :2], np.asarray(res.trajectories))
        lengths = np.asarray(res.lengths)
        np.testing.assert_array_equal(lengths, length)
        end = np.take_along_axis(q, lengths[:, :, None, None], axis=2)[:, :, 0]  # [n, N, nq]: the state after the last step
        np.testing.assert_array_equal(end[..., :2], np.asarray(res.final_xy))
        np.testing.assert_array_equal(q[:, :, length:], np.broadcast_to(end[:, :, None], q[:, :, length:].shape))  # frozen
        end_d = jax.vmap(env.distance_to_goal)(jnp.asarray(maze), jnp.asarray(end[..., :2].reshape(-1, 2)))
        nsd = normalized_shortened_distance(np.asarray(env.start_distance)[maze], np.asarray(end_d))
        np.testing.assert_allclose(nsd.reshape(n, N_EPS).mean(axis=1), np.asarray(res.nsd), rtol=1e-6, atol=1e-7)
    # the teleporting episodes ended at the goal: NSD about 1, from the recorded end states
    assert (np.asarray(res.nsd) > 0.98).all()
