"""The cheaper wall options (`EnvConfig.foot_slots`, `EnvConfig.wall_condim`,
`EnvConfig.wall_collider`) keep walls working: the torso and the feet still stop at a wall
(env_profile.py times them), and the analytic collider gives MJX's own trajectory."""

from __future__ import annotations

import dataclasses
import re

import jax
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


def _carry(h: CamHarness, s, velocity_xy, steps: int):
    """From state ``s``, the ant carried at ``velocity_xy`` (m/s) with its torso held 0.75 m up
    (feet off the floor) for ``steps`` control steps, zero actions. Returns the states after each."""
    states = []
    for _ in range(steps):
        ps = s.pipeline_state
        q = ps.qpos.at[:, 2].set(0.75)
        v = ps.qvel.at[:, :6].set(jnp.array([velocity_xy[0], velocity_xy[1], 0.0, 0.0, 0.0, 0.0]))
        s = h.step(h.reset_like(s, qpos=q, qvel=v), h.zeros_action())
        states.append(s)
    return states


def _push_at_corner1_wall(h: CamHarness, steps: int = 16):
    """The ant carried at 3 m/s towards corner1's wall (y = 8), feet off the floor, B/2 envs in
    corner1 and B/2 in square1 (a free cell). Returns the states after each control step."""
    maze = np.array([CORNER1, SQUARE1] * (B // 2))
    s = h.reset(h.standing_qpos(h.start_xy[CORNER1] + np.array([0.0, 0.5])), maze=maze)
    return _carry(h, s, (0.0, 3.0), steps)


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
        # a straight wall: one box per foot is enough. Only a one-slot layout carries the count;
        # the others keep the env state (and so their checkpoints) as they were before it
        assert ("wall/missed_contact" in s.metrics) == (which == "cheap")
        if which == "cheap":
            assert (np.asarray(s.metrics["wall/missed_contact"]) == 0).all()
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


def _inner_corner(env, radius: float) -> tuple[int, np.ndarray, dict[int, np.ndarray]]:
    """(maze, x-y, {box: gap}) of a point outside every wall box of that maze and within
    ``radius`` of two of them whose nearest faces are perpendicular: an inner (concave) corner,
    not the seam of two flush boxes. Found next to a box corner, offset diagonally by 0.3 radius.
    The two boxes are indices into the maze's valid boxes, each with the x-y vector from its
    nearest point to the corner point."""
    t = env.tables
    for maze in range(env.num_mazes):
        v = np.asarray(t.box_valid[maze])
        c, h = np.asarray(t.box_centre[maze])[v, :2], np.asarray(t.box_half[maze])[v, :2]
        for corner in (c[:, None] + h[:, None] * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])).reshape(-1, 2):
            for off in np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * 0.3 * radius:
                p = corner + off
                gap = np.sign(p - c) * np.maximum(np.abs(p - c) - h, 0.0)  # [K, 2] box -> p
                dist = np.sqrt((gap ** 2).sum(-1))
                near = np.flatnonzero(dist < radius)
                if (dist > 0).all() and len(near) == 2:
                    n1, n2 = gap[near[0]] / dist[near[0]], gap[near[1]] / dist[near[1]]
                    if abs(float(n1 @ n2)) < 1e-6:  # one box's face is along x, the other's along y
                        return maze, p, {int(k): gap[k] for k in near}
    raise AssertionError("no inner corner in the test mazes")


def _foot_placer(h: CamHarness, maze: int):
    """``at(xyz)``: the physics state of one env in ``maze`` standing at its start, with its left
    foot's sphere moved to ``xyz``."""
    s = h.reset(h.standing_qpos(h.start_xy[maze]), maze=np.full(B, maze))
    data = jax.tree.map(lambda x: x[0], s.pipeline_state)
    foot = int(h.env.scene.sphere_geom_ids[1])
    return lambda xyz: data.replace(geom_xpos=data.geom_xpos.at[foot].set(jnp.asarray(xyz, jnp.float32)))


def _missed_with_foot_at(h: CamHarness, maze: int, xy: np.ndarray) -> tuple[float, float]:
    """`missed_contacts` (spheres, depth) for one env in ``maze`` standing at its start, its left
    foot moved to x-y ``xy`` (10 cm up) before the slots are filled."""
    data = _foot_placer(h, maze)([xy[0], xy[1], 0.1])
    model, _ = h.env.model_for(jnp.int32(maze), data)
    return tuple(float(x) for x in h.env.missed_contacts(model, data, jnp.int32(maze)))


def test_missed_contact_at_an_inner_corner(cam, cam_cheap_walls):
    """A foot touching two wall boxes at once (an inner corner): with one slot per foot the
    second box is not held, and `missed_contacts` counts that foot; with two slots (the default)
    both are held. At the maze start nothing touches a wall."""
    radius = float(cam.env.mj_model.geom_size[cam.env.scene.sphere_geom_ids[1], 0])
    maze, corner, _ = _inner_corner(cam.env, radius)
    # in the corner the point is 0.3 r from each of the two perpendicular faces: the one slot
    # holds one box, and the other is missed, r - 0.3 r deep
    count, depth = _missed_with_foot_at(cam_cheap_walls, maze, corner)
    assert count == 1.0 and depth == pytest.approx(0.7 * radius, abs=1e-5)
    assert _missed_with_foot_at(cam, maze, corner) == (0.0, 0.0)
    start = cam.start_xy[maze]
    assert _missed_with_foot_at(cam_cheap_walls, maze, start) == (0.0, 0.0)
    assert cam_cheap_walls.env._checks_missed and not cam.env._checks_missed


def test_point_box_signed_distance_by_hand():
    """Outside: the Euclidean distance to the box; inside: minus the distance to the nearest face."""
    from cdan_jax.env.cam import _point_box_signed_distance

    centre, half = jnp.array([[0.0, 0.0, 0.5]]), jnp.array([[2.0, 1.0, 0.5]])  # x [-2, 2], y [-1, 1], z [0, 1]
    p = jnp.array([[3.0, 0.0, 0.5],    # 1 m beyond the +x face
                   [3.0, 2.0, 0.5],    # beyond an edge: sqrt(1 + 1)
                   [0.0, 0.0, 1.3],    # 0.3 m over the top
                   [1.9, 0.0, 0.5],    # inside, 0.1 m from the +x face
                   [0.0, 0.0, 0.95]])  # inside, 0.05 m under the top
    got = np.asarray(_point_box_signed_distance(p, centre, half))[:, 0]
    np.testing.assert_allclose(got, [1.0, np.sqrt(2.0), 0.3, -0.1, -0.05], atol=1e-6)


def test_missed_depth_is_three_dimensional(cam_cheap_walls):
    """A foot that moved during a step into the box its one slot did not hold: its depth is the
    radius plus how far its centre went in (not capped at the radius), and over the same box's
    top it is only the overlap from above, which the earlier x-y depth could not tell from a foot
    inside the wall."""
    h, env = cam_cheap_walls, cam_cheap_walls.env
    radius = float(env.mj_model.geom_size[env.scene.sphere_geom_ids[1], 0])
    maze, corner, gaps = _inner_corner(env, radius)
    at = _foot_placer(h, maze)
    model, _ = env.model_for(jnp.int32(maze), at([corner[0], corner[1], 0.1]))  # slots filled in the corner
    c = np.asarray(env.tables.box_centre[maze])[np.asarray(env.tables.box_valid[maze])]
    slots = np.asarray(model.geom_pos)[np.asarray(env.scene.slot_geom_ids)[env._slot_owner == 1]]  # the foot's own
    unheld = [k for k in gaps if not np.any(np.all(slots == c[k], -1))]
    assert len(unheld) == 1
    gap = gaps[unheld[0]]  # from that box's nearest point out to the corner
    inside = corner - gap - 0.02 * gap / np.linalg.norm(gap)  # 2 cm past its face, in x-y
    count, depth = env.missed_contacts(model, at([inside[0], inside[1], 0.5]), jnp.int32(maze))
    assert float(count) == 1.0 and float(depth) == pytest.approx(radius + 0.02, abs=1e-5)
    # the same x-y, 0.6 radius over the wall's 1 m top: overlapping from above by 0.4 radius
    count, depth = env.missed_contacts(model, at([inside[0], inside[1], 1.0 + 0.6 * radius]), jnp.int32(maze))
    assert float(count) == 1.0 and float(depth) == pytest.approx(0.4 * radius, abs=1e-5)
    count, depth = env.missed_contacts(model, at([inside[0], inside[1], 1.0 + 1.1 * radius]), jnp.int32(maze))
    assert (float(count), float(depth)) == (0.0, 0.0)


def _push_into_inner_corner(h: CamHarness, steps: int = 30):
    """The ant carried at 3 m/s along the diagonal into the inner corner of `_inner_corner`, feet
    off the floor, all B envs alike. Returns (spheres missed per step [steps], deepest missed
    overlap, deepest overlap of any sphere with any box of the maze), in metres."""
    env = h.env
    radius = float(env.mj_model.geom_size[env.scene.sphere_geom_ids[1], 0])
    maze, p, _ = _inner_corner(env, radius)
    t = env.tables
    v = np.asarray(t.box_valid[maze])
    c, half = np.asarray(t.box_centre[maze])[v, :2], np.asarray(t.box_half[maze])[v, :2]
    free = [d for d in np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) / np.sqrt(2)
            if not np.all(np.abs(p + 0.5 * d - c) <= half, -1).any()]
    assert len(free) == 1  # an inner corner opens onto one quadrant
    d = free[0]
    s = h.reset(h.standing_qpos(p + 1.5 * d), maze=np.full(B, maze))
    missed, deepest_missed, deepest = [], 0.0, 0.0
    radii = np.asarray(env.mj_model.geom_size[env.scene.sphere_geom_ids, 0])
    for s in _carry(h, s, -3.0 * d, steps):
        if "wall/missed_contact" in s.metrics:
            missed.append(float(np.asarray(s.metrics["wall/missed_contact"]).sum()))
            deepest_missed = max(deepest_missed, float(np.asarray(s.metrics["wall/missed_depth"]).max()))
        xy = np.asarray(s.pipeline_state.geom_xpos[:, env.scene.sphere_geom_ids, :2])  # [B, 5, 2]
        gap = np.maximum(np.abs(xy[:, :, None] - c) - half, 0.0)
        deepest = max(deepest, float((radii[None, :, None] - np.sqrt((gap ** 2).sum(-1))).max()))
    return np.array(missed), deepest_missed, deepest


def test_one_foot_slot_misses_contacts_in_an_inner_corner_but_shallowly(cam, cam_cheap_walls):
    """Pushed into an inner corner, one slot per foot leaves a foot on a box it does not hold on
    some steps, and the env counts it; the miss stays about as shallow as the default layout's
    held contacts in the same push (1.64 cm against 1.59 cm, measured 2026-12-24), far from the
    8 cm foot radius that a foot going into the wall would reach."""
    missed, deepest_missed, deepest_cheap = _push_into_inner_corner(cam_cheap_walls)
    _, _, deepest_default = _push_into_inner_corner(cam)
    assert (missed > 0).sum() >= 3, missed
    assert 0.0 < deepest_missed <= deepest_cheap < 0.025, (deepest_missed, deepest_cheap)
    assert deepest_default < 0.025, deepest_default


def test_build_scene_names_the_wall_condims_it_takes():
    from cdan_jax.config import WALL_CONDIMS
    from cdan_jax.env.scene import build_scene

    with pytest.raises(ValueError, match=re.escape(f"one of {WALL_CONDIMS}, got 2")):
        build_scene(wall_condim=2)
