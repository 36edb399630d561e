"""The cheaper wall options (`EnvConfig.foot_slots`, `EnvConfig.wall_condim`,
`EnvConfig.wall_collider`) keep walls working: the torso and the feet still stop at a wall
(env_profile.py times them), and the analytic collider gives MJX's own trajectory."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import B, MAZE_NAMES, TEST_CONFIG, CamHarness

CORNER1, SQUARE1 = MAZE_NAMES.index("corner1"), MAZE_NAMES.index("square1")


@pytest.fixture(scope="module")
def cam_cheap_walls() -> CamHarness:
    """One slot per foot (the torso keeps 2) and frictionless wall contacts: one compile for both."""
    return CamHarness(dataclasses.replace(TEST_CONFIG, foot_slots=1, wall_condim=1))


@pytest.fixture(scope="module")
def cam_analytic() -> CamHarness:
    """The default walls with the analytic sphere-box collider (cdan_jax/env/collide.py)."""
    return CamHarness(dataclasses.replace(TEST_CONFIG, wall_collider="analytic"))


def _push_at_corner1_wall(h: CamHarness, steps: int = 16):
    """The ant carried at 3 m/s towards corner1's wall (y = 8), feet off the floor, B/2 envs in
    corner1 and B/2 in square1 (a free cell). Returns the states after each control step."""
    maze = np.array([CORNER1, SQUARE1] * (B // 2))
    s = h.reset(h.standing_qpos(h.start_xy[CORNER1] + np.array([0.0, 0.5])), maze=maze)
    states = []
    for _ in range(steps):
        ps = s.pipeline_state
        q = ps.qpos.at[:, 2].set(0.75)
        v = ps.qvel.at[:, :6].set(jnp.array([0.0, 3.0, 0.0, 0.0, 0.0, 0.0]))
        s = h.step(h.reset_like(s, qpos=q, qvel=v), h.zeros_action())
        states.append(s)
    return states


def test_scene_counts_and_condim(cam_cheap_walls):
    scene = cam_cheap_walls.env.scene
    assert scene.sphere_slot_counts == (2, 1, 1, 1, 1) and scene.num_slots == 6
    m = scene.mj_model
    assert (m.geom_condim[scene.slot_geom_ids] == 1).all()
    assert (m.geom_priority[scene.slot_geom_ids] > m.geom_priority[scene.sphere_geom_ids].max()).all()


@pytest.mark.parametrize("which", ["default", "cheap", "analytic"])
def test_torso_and_feet_stop_at_the_wall(which, cam, cam_cheap_walls, cam_analytic):
    """Pushed at corner1's wall (`_push_at_corner1_wall`): the torso stops a radius short of it
    and no foot passes it; in square1 (free cell) both go on. The feet reach y = 8 first (they
    stick out 0.8 m ahead), so they are touching it."""
    h = {"default": cam, "cheap": cam_cheap_walls, "analytic": cam_analytic}[which]
    for s in _push_at_corner1_wall(h):
        assert (np.asarray(s.metrics["nan"]) == 0).all()
        assert (np.asarray(s.metrics["wall/slot_overflow"]) == 0).all()
    torso_y = np.asarray(s.pipeline_state.qpos[:, 1])
    feet_y = np.asarray(s.pipeline_state.geom_xpos[:, h.env.scene.sphere_geom_ids[1:], 1]).max(1)
    wall_face = 8.0
    assert (torso_y[0::2] < wall_face - 0.2).all(), torso_y
    assert (feet_y[0::2] < wall_face).all(), feet_y  # foot radius 0.08: at most touching
    assert (torso_y[1::2] > wall_face + 0.5).all() and (feet_y[1::2] > wall_face + 1.0).all()


def test_analytic_collider_follows_mjx_trajectory(cam, cam_analytic):
    """Same pushes, same starts: the analytic collider's bodies follow MJX's own to float
    rounding at every control step, while feet and torso are pressed into the wall."""
    ref, new = _push_at_corner1_wall(cam), _push_at_corner1_wall(cam_analytic)
    worst = 0.0
    for a, b in zip(ref, new):
        qa, qb = np.asarray(a.pipeline_state.qpos), np.asarray(b.pipeline_state.qpos)
        worst = max(worst, float(np.abs(qa - qb).max()))
    assert worst < 1e-3, worst
    # and the pushes did touch: the corner1 envs ended well short of where square1's went
    y = np.asarray(ref[-1].pipeline_state.qpos[:, 1])
    assert y[1::2].min() - y[0::2].max() > 0.5
