"""Continual Ant Maze (CAM) as a brax env on MJX: one compiled step, many mazes per batch.

Every env of a batch sits in its own maze: the maze index lives in the env
state (``info['maze_index']``), and the walls reach the physics through
per-env model fields (the wall *slots* of `cdan_jax.env.scene`, refilled from the
env's maze at every control step). A stage of the curriculum is data
(``info['maze_weights']``, the sampling weights of each new episode's maze), so
all stages run the same compiled program.

Shapes below are for one env; the trainer vmaps over envs.
  obs       [obs_size]  = [proprio (27), torso xy * xy_scale (2), wall rays (R), context (C)]
  disc obs  [disc_size] = the first 29 + R numbers: what a discriminator may see (no context)
  context   [C]         = [one-hot maze (num_mazes), random part (context_random_size)]

Reward (paper section 4.1, ``r = d(p_t, g) - d(p_t+1, g) - eta``; the defaults
are the authors' code, ZhuFengdaaa/gym ``maze`` envs): ``progress_scale * (d_prev - d) - time_penalty
- ctrl_cost * |a|^2 - contact_cost * sum(clip(cfrc_ext)^2) + goal_bonus *
success + healthy_reward * (not fallen)`` (``healthy_reward``: 1 by default, gym's and brax's
ant bonus; 0 in the authors' reward. ``contact_cost``: 0 by default, 5e-4 in the authors' code,
whose mujoco-py 2.x left ``cfrc_ext`` at zero, openai/gym#1541). Each term is in
``metrics['reward/<term>']``. The settings are `cdan_jax.config.EnvConfig`.

Episode end: ``terminated`` on goal (torso inside the goal cell), fall (torso
height outside ``healthy_z_range``) or a NaN in the physics state (the step is
undone, so no NaN is passed on, and counted in ``metrics['nan']``);
``truncated`` at ``episode_length`` (``info['truncation']``, kept apart from
termination so the trainer bootstraps through it). ``info['final_obs']`` is
the true next observation of each step, before any auto-reset.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from cdan_jax.env import distance as distance_lib
from cdan_jax.env import mazes as mazes_lib
from cdan_jax.config import EnvConfig  # the env's settings live with the trainer's (one source)
from cdan_jax.env.collide import analytic_sphere_box
from cdan_jax.env.scene import PARK_Z, Scene, build_scene
# each reward term is in the step's metrics as reward/<term>; they sum to the reward. The names live
# with the other metrics keys, so the report reads them without importing the env
from cdan_jax.runfiles import REWARD_PREFIX, REWARD_TERMS
PROPRIO_SIZE = 27  # qpos[2:] (13) + qvel (14): the standard Ant numbers MJX provides
XY_SIZE = 2


@dataclasses.dataclass(frozen=True)
class MazeTables:
    """Per-maze constants stacked over the batch's mazes (host numpy; device copies live in the env)."""

    names: tuple[str, ...]
    box_centre: np.ndarray  # [n_mazes, K, 3]; padded boxes parked at PARK_Z
    box_half: np.ndarray  # [n_mazes, K, 3]
    box_valid: np.ndarray  # bool [n_mazes, K]
    start_xy: np.ndarray  # [n_mazes, 2]
    goal_lo: np.ndarray  # [n_mazes, 2] goal cell's lower-left corner
    goal_hi: np.ndarray  # [n_mazes, 2]
    start_distance: np.ndarray  # [n_mazes] metres from the start cell centre
    field: np.ndarray  # [n_mazes, H_max, W_max] metres to the goal, padded with the maze's max
    field_spacing: float


def build_maze_tables(maze_list: Sequence[mazes_lib.Maze], cfg: EnvConfig) -> MazeTables:
    boxes = [mazes_lib.wall_boxes(m, cfg.cell_size, cfg.wall_height) for m in maze_list]
    k_max = max(1, max(len(c) for c, _ in boxes))
    n = len(maze_list)
    centre = np.zeros((n, k_max, 3), np.float32)
    centre[..., 2] = PARK_Z
    half = np.full((n, k_max, 3), 0.1, np.float32)
    valid = np.zeros((n, k_max), bool)
    fields = [
        distance_lib.distance_field(m, cfg.cell_size, cfg.samples_per_cell, cfg.distance_metric)
        for m in maze_list
    ]
    h_max = max(f.values.shape[0] for f in fields)
    w_max = max(f.values.shape[1] for f in fields)
    field = np.zeros((n, h_max, w_max), np.float32)
    start_xy, goal_lo, goal_hi, start_d = [], [], [], []
    for i, (m, (c, h), f) in enumerate(zip(maze_list, boxes, fields)):
        centre[i, : len(c)] = c
        half[i, : len(c)] = h
        valid[i, : len(c)] = True
        hh, ww = f.values.shape
        field[i] = f.values.max()
        field[i, :hh, :ww] = f.values
        start_xy.append(m.cell_center(m.start, cfg.cell_size))
        g = m.cell_center(m.goal, cfg.cell_size)
        goal_lo.append(g - cfg.cell_size / 2)
        goal_hi.append(g + cfg.cell_size / 2)
        # from the env's own field: NSD divides the distance the env reads at the end by this
        start_d.append(f.at_cell(m, m.start))
    return MazeTables(
        names=tuple(m.name for m in maze_list),
        box_centre=centre,
        box_half=half,
        box_valid=valid,
        start_xy=np.array(start_xy, np.float32),
        goal_lo=np.array(goal_lo, np.float32),
        goal_hi=np.array(goal_hi, np.float32),
        start_distance=np.array(start_d, np.float32),
        field=field,
        field_spacing=float(fields[0].spacing),
    )


def _point_box_distance_xy(p: jax.Array, centre: jax.Array, half: jax.Array) -> jax.Array:
    """Distance in the x-y plane from points p [..., 2] to boxes [K, 3] -> [..., K]."""
    d = jnp.maximum(jnp.abs(p[..., None, :] - centre[:, :2]) - half[:, :2], 0.0)
    return jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)


def _point_box_signed_distance(p: jax.Array, centre: jax.Array, half: jax.Array) -> jax.Array:
    """Signed distance in 3-D from points p [..., 3] to axis-aligned boxes [K, 3] -> [..., K]:
    the distance to the box outside it, minus the distance to its nearest face inside it."""
    q = jnp.abs(p[..., None, :] - centre) - half  # [..., K, 3] > 0: outside along that axis
    outside = jnp.sqrt(jnp.sum(jnp.maximum(q, 0.0) ** 2, axis=-1) + 1e-12)
    return jnp.where(jnp.all(q < 0, axis=-1), jnp.max(q, axis=-1), outside)


def ray_box_distances(origin: jax.Array, dirs: jax.Array, lo: jax.Array, hi: jax.Array,
                      valid: jax.Array, max_range: float) -> jax.Array:
    """2-D ray casting against axis-aligned boxes (slab method).

    origin [2], dirs [R, 2] (unit), lo/hi [K, 2], valid [K] -> distance [R], max_range when no hit.
    A ray starting inside a box reads 0.
    """
    safe = jnp.where(jnp.abs(dirs) < 1e-9, 1e-9, dirs)[:, None, :]  # [R, 1, 2]
    t1 = (lo[None] - origin) / safe
    t2 = (hi[None] - origin) / safe
    t_near = jnp.max(jnp.minimum(t1, t2), axis=-1)  # [R, K]
    t_far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    hit = (t_far >= jnp.maximum(t_near, 0.0)) & valid[None]
    t = jnp.where(hit, jnp.maximum(t_near, 0.0), max_range)
    return jnp.minimum(jnp.min(t, axis=-1), max_range)


class ContinualAntMaze(Env):
    """The CAM env: brax `Env` API (`reset`, `step`, `State`) on `mujoco.mjx`.

    Args:
      maze_list: the mazes of the batch (maze index = position in this list, which is
        also the one-hot of the context); `Maze` objects or shipped names ("line").
        Default: the paper's curriculum.
      config: `EnvConfig`.
      maze_weights: default sampling weights of a new episode's maze ([n_mazes]);
        default uniform. The trainer overrides them per stage in ``info['maze_weights']``.
    """

    def __init__(self, maze_list: Sequence[mazes_lib.Maze] | None = None,
                 config: EnvConfig = EnvConfig(), maze_weights: Sequence[float] | None = None,
                 **overrides):
        if overrides:
            config = dataclasses.replace(config, **overrides)
        if maze_list is None:
            maze_list = mazes_lib.load_curriculum()
        maze_list = [mazes_lib.resolve_maze(m) if isinstance(m, str) else m for m in maze_list]
        if len(maze_list) == 0:
            raise ValueError("ContinualAntMaze needs at least one maze")
        self.config = config
        self.maze_list = tuple(maze_list)
        self.tables = build_maze_tables(self.maze_list, config)
        k_max = self.tables.box_centre.shape[1]
        self.scene: Scene = build_scene(
            config.wall_mode, num_boxes=k_max, slots_per_sphere=config.slots_per_sphere,
            physics=config.physics, foot_slots=config.foot_slots, wall_condim=config.wall_condim)
        self.mj_model = self.scene.mj_model
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)
        self.num_mazes = len(self.maze_list)
        self.context_size = self.num_mazes + config.context_random_size
        self.disc_observation_size = PROPRIO_SIZE + XY_SIZE + config.wall_rays
        self._obs_size = self.disc_observation_size + self.context_size
        w = np.ones(self.num_mazes) if maze_weights is None else np.asarray(maze_weights, float)
        if w.shape != (self.num_mazes,) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"maze_weights must be {self.num_mazes} non-negative numbers with a positive sum")
        self.default_maze_weights = jnp.asarray(w / w.sum(), jnp.float32)
        t = self.tables
        self._box_centre = jnp.asarray(t.box_centre)
        self._box_half = jnp.asarray(t.box_half)
        self._box_valid = jnp.asarray(t.box_valid)
        self._start_xy = jnp.asarray(t.start_xy)
        self._goal_lo = jnp.asarray(t.goal_lo)
        self._goal_hi = jnp.asarray(t.goal_hi)
        self.start_distance = jnp.asarray(t.start_distance)
        self._field = jnp.asarray(t.field)
        self._init_joints = jnp.asarray(self.scene.init_qpos[7:], jnp.float32)
        self._slot_ids = jnp.asarray(self.scene.slot_geom_ids)
        self._sphere_ids = jnp.asarray(self.scene.sphere_geom_ids)
        counts = self.scene.sphere_slot_counts
        # slot k belongs to sphere _slot_owner[k] and holds its _slot_rank[k]-th nearest box
        self._slot_owner = np.repeat(np.arange(len(counts)), counts).astype(np.int32)
        self._slot_rank = np.concatenate([np.arange(c) for c in counts]).astype(np.int32) if counts else None
        # a layout that gives a sphere one slot can miss an inner corner's second box: check it
        self._checks_missed = bool(counts) and min(counts) < 2
        self._sphere_radius = jnp.asarray(self.mj_model.geom_size[self.scene.sphere_geom_ids, 0], jnp.float32)

    def observation_parts(self) -> dict[str, tuple[int, int]]:
        """Each part of the observation -> its [start, stop) entries (see the module docstring)."""
        p, r = PROPRIO_SIZE, PROPRIO_SIZE + XY_SIZE
        parts = {"proprio": (0, p), "position": (p, r)}
        if self.config.wall_rays > 0:
            parts["rays"] = (r, r + self.config.wall_rays)
        parts["context"] = (self.disc_observation_size, self._obs_size)
        return parts

    # ------------------------------------------------------------------ brax API
    @property
    def observation_size(self) -> int:
        return self._obs_size

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.config.physics.timestep * self.config.n_frames

    def reset(self, rng: jax.Array) -> State:
        """A new episode in a maze drawn from the default weights."""
        return self.reset_with_weights(rng, self.default_maze_weights)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step; with ``auto_reset`` a finished episode restarts in a new maze."""
        next_state = self.step_no_reset(state, action)
        return self.auto_reset(next_state) if self.config.auto_reset else next_state

    def auto_reset(self, next_state: State) -> State:
        """``next_state`` (from `step_no_reset`), or a fresh episode in a new maze where it is done;
        its reward, done and metrics stay those of the step that ended."""
        rng, key = jax.random.split(next_state.info["rng"])
        fresh = self.reset_with_weights(key, next_state.info["maze_weights"])
        done = next_state.done > 0
        pick = lambda a, b: jnp.where(done, a, b)  # per env: done is a scalar under vmap
        merged_info = dict(next_state.info)  # final_obs and truncation stay those of the ended episode
        for k in ("maze_index", "context", "steps", "distance"):
            merged_info[k] = pick(fresh.info[k], next_state.info[k])
        merged_info["rng"] = rng
        return next_state.replace(
            pipeline_state=jax.tree.map(pick, fresh.pipeline_state, next_state.pipeline_state),
            obs=pick(fresh.obs, next_state.obs),
            info=merged_info,
        )

    # ------------------------------------------------------------------ resets
    def reset_with_weights(self, rng: jax.Array, maze_weights: jax.Array) -> State:
        k_maze, k_rest = jax.random.split(rng)
        logits = jnp.where(maze_weights > 0, jnp.log(jnp.maximum(maze_weights, 1e-30)), -jnp.inf)
        maze_index = jax.random.categorical(k_maze, logits).astype(jnp.int32)
        return self.reset_to_maze(k_rest, maze_index, maze_weights)

    def sample_context(self, rng: jax.Array, maze_index: jax.Array) -> jax.Array:
        """[C]: one-hot of the maze and a fresh random part drawn at each episode start."""
        one_hot = jax.nn.one_hot(maze_index, self.num_mazes, dtype=jnp.float32)
        noise = jax.random.uniform(rng, (self.config.context_random_size,), minval=-1.0, maxval=1.0)
        return jnp.concatenate([one_hot, noise])

    def random_start_physics(self, rng: jax.Array, maze_index: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(qpos [nq], qvel [nv]): torso at the start cell's centre, random yaw, small joint noise."""
        cfg = self.config
        k_yaw, k_q, k_v = jax.random.split(rng, 3)
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi) if cfg.random_yaw else 0.0
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        joints = self._init_joints + jax.random.uniform(
            k_q, self._init_joints.shape, minval=-cfg.reset_joint_noise, maxval=cfg.reset_joint_noise)
        qpos = jnp.concatenate([self._start_xy[maze_index], jnp.array([self.scene.init_qpos[2]]), quat, joints])
        qvel = cfg.reset_vel_noise * jax.random.normal(k_v, (self.mj_model.nv,))
        return qpos.astype(jnp.float32), qvel.astype(jnp.float32)

    def reset_to_maze(self, rng: jax.Array, maze_index: jax.Array,
                      maze_weights: jax.Array | None = None) -> State:
        """A new episode in the given maze, random pose and fresh context."""
        k_pose, k_ctx, k_next = jax.random.split(rng, 3)
        maze_index = jnp.asarray(maze_index, jnp.int32)
        qpos, qvel = self.random_start_physics(k_pose, maze_index)
        context = self.sample_context(k_ctx, maze_index)
        return self.reset_from_physics(qpos, qvel, maze_index, context, rng=k_next,
                                       maze_weights=maze_weights)

    def reset_from_physics(self, qpos: jax.Array, qvel: jax.Array, maze_index: jax.Array,
                           context: jax.Array, rng: jax.Array, steps: jax.Array | int = 0,
                           qacc_warmstart: jax.Array | None = None,
                           maze_weights: jax.Array | None = None) -> State:
        """A state from a stored physics state, maze and context (self-correction's replay).

        With the same (qpos, qvel, qacc_warmstart) and the same actions, `step`
        reproduces the same states: the solver's warm start is part of the state
        because with 1 Newton iteration the result depends on it.
        """
        maze_index = jnp.asarray(maze_index, jnp.int32)
        data = self._data0.replace(
            qpos=qpos, qvel=qvel,
            qacc_warmstart=jnp.zeros_like(self._data0.qacc_warmstart) if qacc_warmstart is None else qacc_warmstart)
        # kinematics places the spheres; keep the given qpos bit for bit (kinematics
        # re-normalises the free joint's quaternion, which moves it by an ulp and breaks
        # exact replay)
        data = mjx.kinematics(self.mjx_model, data).replace(qpos=qpos)
        weights = self.default_maze_weights if maze_weights is None else maze_weights
        info = {
            "rng": rng,
            "maze_index": maze_index,
            "context": context,
            "maze_weights": weights,
            "steps": jnp.asarray(steps, jnp.int32),
            "distance": self.distance_to_goal(maze_index, qpos[:2]),
            "truncation": jnp.zeros(()),
            "final_obs": jnp.zeros(self._obs_size),
        }
        obs = self._observation(data, context, maze_index)
        info["final_obs"] = obs
        zero = jnp.zeros(())
        return State(pipeline_state=data, obs=obs, reward=zero, done=zero,
                     metrics=self._zero_metrics(), info=info)

    # ------------------------------------------------------------------ dynamics
    def step_no_reset(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        data0 = state.pipeline_state
        maze = state.info["maze_index"]
        model, overflow = self.model_for(maze, data0)
        # under brax's AutoResetWrapper the physics state may have been swapped back to the
        # episode's first one while info['distance'] still holds the ended episode's end
        prev_distance = (self.distance_to_goal(maze, data0.qpos[:2]) if cfg.brax_wrappers
                         else state.info["distance"])
        action = jnp.clip(action, -1.0, 1.0)
        data = data0.replace(ctrl=action)
        with analytic_sphere_box(cfg.wall_collider == "analytic"):  # MJX picks its collider while tracing
            data = jax.lax.fori_loop(0, cfg.n_frames, lambda _, d: mjx.step(model, d), data)
        if cfg.contact_cost > 0:
            data = mjx.rne_postconstraint(model, data)
        nan = jnp.any(jnp.isnan(data.qpos)) | jnp.any(jnp.isnan(data.qvel))
        # undo a diverged step: NaN never reaches observations, rewards or later steps
        data = jax.tree.map(lambda new, old: jnp.where(nan, old, new), data, data0)

        xy, z = data.qpos[:2], data.qpos[2]
        distance = self.distance_to_goal(maze, xy)
        success = jnp.all((xy >= self._goal_lo[maze]) & (xy <= self._goal_hi[maze]))
        fell = (z < cfg.healthy_z_range[0]) | (z > cfg.healthy_z_range[1])
        terms = {
            "progress": cfg.progress_scale * (prev_distance - distance),
            "time": -cfg.time_penalty * jnp.ones(()),
            "ctrl": -cfg.ctrl_cost * jnp.sum(action * action),
            "contact": self._contact_term(data),
            "goal": cfg.goal_bonus * success.astype(jnp.float32),
            "healthy": cfg.healthy_reward * (~fell).astype(jnp.float32),
        }
        terms = {k: jnp.where(nan, 0.0, v) for k, v in terms.items()}
        reward = sum(terms.values())
        terminated = success | fell | nan
        steps = state.info["steps"] + (0 if cfg.brax_wrappers else 1)  # brax's EpisodeWrapper counts
        if cfg.episode_length > 0:
            truncated = (steps >= cfg.episode_length) & ~terminated
        else:
            truncated = jnp.zeros((), bool)
        done = terminated | truncated
        obs = self._observation(data, state.info["context"], maze)
        info = dict(state.info)
        info.update(steps=steps, distance=distance, truncation=truncated.astype(jnp.float32),
                    final_obs=obs)
        metrics = {f"{REWARD_PREFIX}{k}": v for k, v in terms.items()}
        metrics.update(
            distance=distance,
            success=success.astype(jnp.float32),
            fell=(fell & ~nan).astype(jnp.float32),
            nan=nan.astype(jnp.float32),
            truncated=truncated.astype(jnp.float32),
            x=xy[0], y=xy[1],
        )
        metrics["wall/slot_overflow"] = overflow
        if self._checks_missed:  # only there: the other layouts keep the state (and checkpoints) as before
            metrics["wall/missed_contact"], metrics["wall/missed_depth"] = self.missed_contacts(model, data, maze)
        return state.replace(pipeline_state=data, obs=obs, reward=reward,
                             done=done.astype(jnp.float32), metrics=metrics, info=info)

    def model_for(self, maze_index: jax.Array, data: mjx.Data) -> tuple[mjx.Model, jax.Array]:
        """The MJX model with this env's wall slots filled; and the overflow flag (float [])."""
        mode = self.config.wall_mode
        if mode == "none":
            return self.mjx_model, jnp.zeros(())
        centre, half = self._box_centre[maze_index], self._box_half[maze_index]
        if mode == "union":
            slot_c, slot_h, overflow = centre, half, jnp.zeros(())
        elif len(set(self.scene.sphere_slot_counts)) > 1:
            slot_c, slot_h, overflow = self._nearest_uneven(data, centre, half, self._box_valid[maze_index])
        else:
            m = self.config.slots_per_sphere
            spheres = data.geom_xpos[self._sphere_ids, :2]  # [5, 2]
            dist = _point_box_distance_xy(spheres, centre, half)  # [5, K]
            dist = jnp.where(self._box_valid[maze_index][None], dist, jnp.inf)
            k = dist.shape[1]
            if k <= m:  # fewer boxes than slots: every sphere gets them all (+ parked fillers)
                idx = jnp.broadcast_to(jnp.arange(m) % k, (5, m))
                valid = jnp.broadcast_to(jnp.arange(m) < k, (5, m)) & jnp.isfinite(
                    jnp.take_along_axis(dist, idx, axis=1))
                overflow = jnp.zeros(())
            else:
                neg, idx = jax.lax.top_k(-dist, m + 1)
                overflow = jnp.any(-neg[:, m] < self.config.overflow_margin).astype(jnp.float32)
                idx, valid = idx[:, :m], jnp.isfinite(neg[:, :m])
            slot_c = jnp.where(valid[..., None], centre[idx], jnp.array([0.0, 0.0, PARK_Z])).reshape(-1, 3)
            slot_h = jnp.where(valid[..., None], half[idx], 0.1).reshape(-1, 3)
        geom_pos = self.mjx_model.geom_pos.at[self._slot_ids].set(slot_c)
        geom_size = self.mjx_model.geom_size.at[self._slot_ids].set(slot_h)
        return self.mjx_model.tree_replace({"geom_pos": geom_pos, "geom_size": geom_size}), overflow

    def missed_contacts(self, model: mjx.Model, data: mjx.Data,
                        maze_index: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(spheres, depth): how many spheres (float [], 0-5) overlap a wall box of their maze that
        none of their own slots in ``model`` holds, and the deepest such overlap (metres, [], 0 if
        none): the sphere's radius minus the signed 3-D distance from its centre to the box, so a
        centre inside the box gives more than the radius (radius + the distance to the nearest
        face), and a foot resting on a box's top from above gives only its soft penetration.

        ``model`` is the step's (`model_for` at its start), ``data`` the physics state after it.
        (An earlier version took the overlap in x-y only, with the sphere's bottom below the box's
        top, capped at the radius, so it could not tell a foot in a wall from one over its top;
        `benchmarks/results/issue13_h200/walls_run/` logged that version.) The env logs the two as ``wall/missed_contact`` and ``wall/missed_depth``
        for layouts that give a sphere fewer than two slots (``foot_slots=1``,
        ``slots_per_sphere=1``), and only those (the others carry no such metric, so their state
        and checkpoints are as before it). With two, a sphere can touch two boxes at once (an inner
        corner) and both are held (`wall/slot_overflow` counts the rarer case of a third box
        within the margin). The depth is what tells a miss that matters: a held contact is soft too
        and lets a sphere in by a centimetre or two, so a shallow miss can be one that a held slot
        would not have changed, and a flush seam between two boxes counts as well.
        """
        depth = self.unheld_overlaps(model, data, maze_index)  # [5, K]
        return jnp.sum(jnp.any(depth > 0, axis=1)).astype(jnp.float32), jnp.max(depth).astype(jnp.float32)

    def unheld_overlaps(self, model: mjx.Model, data: mjx.Data, maze_index: jax.Array) -> jax.Array:
        """[5, K]: how deep each sphere overlaps each wall box of its maze that none of its own
        slots in ``model`` holds (metres, as in `missed_contacts`), 0 where it does not or a slot
        holds the box. K is the padded box count; padding boxes give 0."""
        centre, half = self._box_centre[maze_index], self._box_half[maze_index]  # [K, 3]
        sphere = data.geom_xpos[self._sphere_ids]  # [5, 3]
        r = self._sphere_radius[:, None]  # [5, 1]
        depth = r - _point_box_signed_distance(sphere, centre, half)  # [5, K] > 0: overlapping
        overlap = (depth > 0) & self._box_valid[maze_index][None]  # [5, K]
        slot_c, slot_h = model.geom_pos[self._slot_ids], model.geom_size[self._slot_ids]  # [n_slots, 3]
        # a slot holds box k when it was filled with it (copied, so equal bit for bit)
        fills = jnp.all(slot_c[:, None] == centre[None], -1) & jnp.all(slot_h[:, None] == half[None], -1)
        owns = jnp.asarray(self._slot_owner[None, :] == np.arange(len(self._sphere_ids))[:, None])  # [5, n_slots]
        held = jnp.any(owns[:, :, None] & fills[None], axis=1)  # [5, K]
        return jnp.where(overlap & ~held, depth, 0.0)

    def _nearest_uneven(self, data, centre, half, box_valid):
        """"nearest" slots when the spheres own different numbers of slots (foot_slots != M)."""
        counts = self.scene.sphere_slot_counts
        spheres = data.geom_xpos[self._sphere_ids, :2]  # [5, 2]
        dist = jnp.where(box_valid[None], _point_box_distance_xy(spheres, centre, half), jnp.inf)  # [5, K]
        k = dist.shape[1]
        n_top = min(max(counts) + 1, k)
        neg, idx = jax.lax.top_k(-dist, n_top)  # nearest first
        rank = np.minimum(self._slot_rank, n_top - 1)
        box = idx[self._slot_owner, rank]  # [n_slots]
        valid = jnp.isfinite(neg[self._slot_owner, rank]) & jnp.asarray(self._slot_rank < k)
        overflow = jnp.zeros((), bool)
        for s, c in enumerate(counts):  # a box beyond the sphere's own slots within the margin
            if c < k:
                overflow = overflow | (-neg[s, c] < self.config.overflow_margin)
        slot_c = jnp.where(valid[:, None], centre[box], jnp.array([0.0, 0.0, PARK_Z]))
        slot_h = jnp.where(valid[:, None], half[box], 0.1)
        return slot_c, slot_h, overflow.astype(jnp.float32)

    # ------------------------------------------------------------------ helpers
    def distance_to_goal(self, maze_index: jax.Array, xy: jax.Array) -> jax.Array:
        """Geodesic distance (metres) from torso xy [2] to the maze's goal, bilinear on the fine field."""
        return distance_lib.lookup_distance(self._field[maze_index], self.tables.field_spacing, xy)

    def disc_observation(self, obs: jax.Array) -> jax.Array:
        """[..., obs_size] -> [..., disc_size]: the observation without the context (no task id)."""
        return obs[..., : self.disc_observation_size]

    def wall_rays(self, data: mjx.Data, maze_index: jax.Array) -> jax.Array:
        """[R] wall ranges / ray_range in [0, 1], rays over a span of pi around the torso's heading."""
        cfg = self.config
        quat = data.qpos[3:7]
        yaw = jnp.arctan2(2 * (quat[0] * quat[3] + quat[1] * quat[2]), 1 - 2 * (quat[2] ** 2 + quat[3] ** 2))
        angles = yaw + jnp.linspace(-jnp.pi / 2, jnp.pi / 2, cfg.wall_rays)
        dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
        c, h = self._box_centre[maze_index], self._box_half[maze_index]
        d = ray_box_distances(data.qpos[:2], dirs, c[:, :2] - h[:, :2], c[:, :2] + h[:, :2],
                              self._box_valid[maze_index], cfg.ray_range)
        return d / cfg.ray_range

    def _observation(self, data: mjx.Data, context: jax.Array, maze_index: jax.Array) -> jax.Array:
        parts = [data.qpos[2:], data.qvel, data.qpos[:2] * self.config.xy_scale]
        if self.config.wall_rays > 0:
            parts.append(self.wall_rays(data, maze_index))
        parts.append(context)
        return jnp.concatenate(parts).astype(jnp.float32)

    def _contact_term(self, data: mjx.Data) -> jax.Array:
        if self.config.contact_cost <= 0:
            return jnp.zeros(())
        impl = getattr(data, "_impl", None)  # newer MJX keeps cfrc_ext in the backend's data
        cfrc_ext = getattr(impl, "cfrc_ext", None) if impl is not None else None
        f = jnp.clip(data.cfrc_ext if cfrc_ext is None else cfrc_ext, -1.0, 1.0)
        return -self.config.contact_cost * jnp.sum(f * f)

    def _zero_metrics(self) -> dict[str, jax.Array]:
        z = jnp.zeros(())
        keys = [f"{REWARD_PREFIX}{k}" for k in REWARD_TERMS]
        keys += ["distance", "success", "fell", "nan", "truncated", "x", "y", "wall/slot_overflow"]
        keys += ["wall/missed_contact", "wall/missed_depth"] if self._checks_missed else []
        return {k: z for k in keys}


def register() -> None:
    """Registers the env with brax as ``continual_ant_maze`` (idempotent).

    Call it before ``brax.envs.get_environment("continual_ant_maze", ...)``; for brax's own
    trainers pass ``brax_wrappers=True`` (see `EnvConfig.brax_wrappers` and the README's
    "brax's trainers on this env"). Importing this module registers nothing: brax's registry
    is global state, and this package's trainer builds the env directly.
    """
    from brax import envs

    envs.register_environment("continual_ant_maze", ContinualAntMaze)
