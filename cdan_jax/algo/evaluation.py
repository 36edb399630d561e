"""Evaluation on Continual Ant Maze: shortened distance (SD) and the paper's NSD.

Paper, section 4.1: the score of a trajectory is how much closer to the goal it
ended than it started, ``SD = d(p_0, g) - d(p_n, g)``; Table 1 lists the mean SD
per maze in 2 m units, and the "% NSD" column is the mean over mazes and
trajectories of ``SD / d(p_0, g)`` (the authors' code averaged the unnormalised
SD instead: the authors' evaluation code, ZhuFengdaaa/gym maze envs). Here ``d`` is the env's distance to the goal
(`ContinualAntMaze.distance_to_goal`, metres, the grid metric of Table 1 by
default), ``d(p_0, g)`` the maze's start distance (``env.start_distance``: every
evaluation episode starts at the centre of the start cell) and ``p_n`` the torso
position where the episode ended: at the first ``done`` (goal, fall, a NaN step
that the env undid) or at the step limit.

`make_evaluate` rolls ``episodes_per_maze`` episodes in every maze of
``env.maze_list`` at once (one batch, one compiled program, no auto-reset) and
returns per-maze means (and, on request, every step's qpos, e.g. to render a video of
exactly the episodes it scored); `eval_to_dict` turns them into JSON.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np

from cdan_jax.paper import UNIT_M  # Table 1's distance unit, 2 m

__all__ = [
    "UNIT_M",
    "shortened_distance",
    "normalized_shortened_distance",
    "EvalResult",
    "make_evaluate",
    "eval_to_dict",
]


def shortened_distance(start_distance, end_distance):
    """SD = d(p_0, g) - d(p_n, g) in the inputs' unit (metres here), elementwise; np or jnp."""
    return start_distance - end_distance


def normalized_shortened_distance(start_distance, end_distance):
    """SD / d(p_0, g): the paper's per-episode NSD term, a fraction (1 = at the goal cell's centre;
    a success ends on entering the goal cell, half a cell short of it, so it scores 0.85-0.94:
    README, "NSD tops out under 100%").

    Negative when the episode ended farther from the goal than it started. The start
    distance must be positive (a maze's start is never its goal).
    """
    return shortened_distance(start_distance, end_distance) / start_distance


@flax.struct.dataclass
class EvalResult:
    """Per-maze evaluation numbers; maze order = ``env.maze_list``. N = episodes per maze."""

    sd_m: jax.Array  # [n_mazes] mean SD, metres
    sd_units: jax.Array  # [n_mazes] mean SD in Table 1's 2 m units (sd_m / 2)
    nsd: jax.Array  # [n_mazes] mean NSD, fraction
    success_rate: jax.Array  # [n_mazes] episodes that reached the goal cell
    fall_rate: jax.Array  # [n_mazes] episodes that ended by the torso-height rule
    mean_return: jax.Array  # [n_mazes] mean undiscounted episode return
    mean_length: jax.Array  # [n_mazes] mean control steps per episode
    start_distance_m: jax.Array  # [n_mazes] d(p_0, g), metres (Table 1's "distance" row x 2)
    trajectories: jax.Array  # [n_mazes, N, T_rec, 2] torso x-y at steps 0, r, 2r, ... (r = record_every)
    final_xy: jax.Array  # [n_mazes, N, 2] torso x-y where the episode ended
    lengths: jax.Array  # int [n_mazes, N]
    # [n_mazes, N, max_steps + 1, nq] every step's qpos (the first: the start pose), frozen after the
    # first done like the rest; only with make_evaluate(record_qpos=True), else None
    qpos: jax.Array | None = None

    @property
    def nsd_percent(self) -> jax.Array:
        """Table 1's "% NSD": mean over mazes of the per-maze mean NSD, x 100."""
        return jnp.mean(self.nsd) * 100.0


def _select(mask: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Per-env where: mask [B] broadcast over a leaf [B, ...]."""
    return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)), a, b)


def make_evaluate(env, policy_fn: Callable[[Any, jax.Array, jax.Array], jax.Array],
                  episodes_per_maze: int, max_steps: int | None = None, record_every: int = 10,
                  record_qpos: bool = False):
    """Returns a jitted ``evaluate(params, key, layout=-1) -> EvalResult``.

    Args:
      env: a `ContinualAntMaze` (any config; ``auto_reset`` is not used: episodes are
        rolled with ``env.step_no_reset``).
      policy_fn: ``policy_fn(params, obs [B, obs_size], key) -> action [B, action_size]``,
        ``B = env.num_mazes * episodes_per_maze``; env ``b`` is in maze ``b // episodes_per_maze``.
        It is called on every step, also for episodes already over (their actions are ignored).
      episodes_per_maze: N, episodes per maze (the paper: 50).
      max_steps: control steps rolled (default ``env.config.episode_length``). The env's own
        time limit still applies: an episode truncated by it is over.
      record_every: trajectory sampling period in steps; ``T_rec = max_steps // record_every + 1``
        points, the first being the start position.
      record_qpos: also return every step's full ``qpos`` (``EvalResult.qpos``), e.g. to render
        the episodes; off by default, since it holds ``max_steps + 1`` x B x nq floats.

    The program's ``layout`` (an int, traced): -1, the default, puts env ``b`` in maze
    ``b // episodes_per_maze``; ``j >= 0`` puts every env in maze ``j`` (e.g. an open room) and only
    its *context* is that of maze ``b // episodes_per_maze``: the paper's diversity plot
    (trajectories by context in one open square), whose per-"maze" numbers then describe contexts.
    Traced, so the evaluation and the diversity rollout share one compiled program.

    Each episode starts from the centre of its maze's start cell with a random pose
    (``env.reset_to_maze``). Once an episode is done its state is frozen (``jnp.where``), so
    its end position, length, return and success are those of the first ``done``.
    """
    n_mazes = env.num_mazes
    n_eps = int(episodes_per_maze)
    if n_eps < 1:
        raise ValueError("episodes_per_maze must be >= 1")
    horizon = env.config.episode_length if max_steps is None else int(max_steps)
    if horizon < 1:
        raise ValueError("max_steps must be >= 1 (give it explicitly when episode_length is 0)")
    if record_every < 1:
        raise ValueError("record_every must be >= 1")
    batch = n_mazes * n_eps
    context_index = jnp.repeat(jnp.arange(n_mazes, dtype=jnp.int32), n_eps)
    start_distance = env.start_distance  # [n_mazes]

    def per_maze(x):
        return x.reshape((n_mazes, n_eps) + x.shape[1:])

    def evaluate(params, key, layout=-1) -> EvalResult:
        k_reset, k_policy, k_ctx = jax.random.split(key, 3)
        layout = jnp.asarray(layout, jnp.int32)
        in_room = layout >= 0  # [] every env in maze `layout`, with the context of maze b // N
        maze_index = jnp.where(in_room, layout, context_index)
        state = jax.vmap(env.reset_to_maze, in_axes=(0, 0, None))(
            jax.random.split(k_reset, batch), maze_index, env.default_maze_weights)
        # same room, the context of another maze (a select, not a branch: one program for both;
        # where in_room is false the reset's own obs and context are kept, to the bit)
        ctx = jax.vmap(env.sample_context)(jax.random.split(k_ctx, batch), context_index)
        room_obs = jnp.concatenate([env.disc_observation(state.obs), ctx], -1)
        state = state.replace(obs=jnp.where(in_room, room_obs, state.obs),
                              info={**state.info, "context": jnp.where(in_room, ctx, state.info["context"])})
        q0 = state.pipeline_state.qpos  # [B, nq]
        p0 = q0[:, :2]

        def body(carry, k):
            state, done, ret, length = carry
            action = policy_fn(params, state.obs, k)
            nxt = jax.vmap(env.step_no_reset)(state, action)
            alive = ~done
            ret = ret + jnp.where(alive, nxt.reward, 0.0)
            length = length + alive.astype(jnp.int32)
            state = jax.tree.map(lambda new, old: _select(done, old, new), nxt, state)
            done = done | (nxt.done > 0)
            qpos = state.pipeline_state.qpos
            return (state, done, ret, length), qpos if record_qpos else qpos[:, :2]

        carry0 = (state, jnp.zeros(batch, bool), jnp.zeros(batch), jnp.zeros(batch, jnp.int32))
        # Under an outer vmap over keys (the trainer's seeds) the counters above and the reset's
        # constant fields start unbatched and leave the first step batched; lax.scan's batching rule
        # then batches the body a second time (its fixpoint), the MJX step included. Tied to the
        # key-dependent start obs (`select(tie, x, x)` is x, to the bit) they are batched from the
        # start: about 30% less trace time for the trainer's one-seed evaluation (CPU, runs interleaved:
        # 10.5-12.4 s against 15.7-17.5 s).
        tie = state.obs.ravel()[0] > 0
        carry0 = jax.tree.map(lambda x: jax.lax.select(jnp.broadcast_to(tie, x.shape), x, x), carry0)
        (state, done, ret, length), recorded = jax.lax.scan(
            body, carry0, jax.random.split(k_policy, horizon))  # [horizon, B, nq or 2]
        xy = recorded[..., :2]
        final_xy = state.pipeline_state.qpos[:, :2]
        end_d = jax.vmap(env.distance_to_goal)(maze_index, final_xy)
        start_d = start_distance[maze_index]
        sd = shortened_distance(start_d, end_d)
        nsd = normalized_shortened_distance(start_d, end_d)
        traj = jnp.concatenate([p0[None], xy], axis=0)[::record_every]  # [T_rec, B, 2]
        traj = per_maze(jnp.swapaxes(traj, 0, 1))
        mean = lambda x: jnp.mean(per_maze(x.astype(jnp.float32)), axis=1)
        qpos = None
        if record_qpos:  # [horizon + 1, B, nq] -> [n_mazes, N, horizon + 1, nq]
            qpos = per_maze(jnp.swapaxes(jnp.concatenate([q0[None], recorded], axis=0), 0, 1))
        sd_m = mean(sd)
        return EvalResult(
            sd_m=sd_m,
            sd_units=sd_m / UNIT_M,
            nsd=mean(nsd),
            success_rate=mean(state.metrics["success"]),
            fall_rate=mean(state.metrics["fell"]),
            mean_return=mean(ret),
            mean_length=mean(length),
            start_distance_m=start_distance,
            trajectories=traj,
            final_xy=per_maze(final_xy),
            lengths=per_maze(length),
            qpos=qpos,
        )

    return jax.jit(evaluate)


def eval_to_dict(result: EvalResult, maze_names: Sequence) -> dict:
    """JSON-ready summary (python floats): per-maze numbers, their means and ``nsd_percent``.

    ``maze_names``: names or `Maze` objects in ``env.maze_list`` order. Trajectories and
    per-episode arrays are left out.
    """
    names = [getattr(m, "name", m) for m in maze_names]
    host = jax.tree.map(np.asarray, result)
    if len(names) != host.nsd.shape[0]:
        raise ValueError(f"{len(names)} maze names for {host.nsd.shape[0]} mazes")
    fields = ("sd_m", "sd_units", "nsd", "success_rate", "fall_rate", "mean_return",
              "mean_length", "start_distance_m")
    mazes = {}
    for i, name in enumerate(names):
        row = {f: float(getattr(host, f)[i]) for f in fields}
        row["start_distance_units"] = row["start_distance_m"] / UNIT_M
        row["nsd_percent"] = 100.0 * row["nsd"]
        row["episodes"] = int(host.lengths.shape[1])
        mazes[str(name)] = row
    return {
        "nsd_percent": float(np.mean(host.nsd) * 100.0),
        "mean_sd_units": float(np.mean(host.sd_units)),
        "mean_success_rate": float(np.mean(host.success_rate)),
        "mean_return": float(np.mean(host.mean_return)),
        "episodes_per_maze": int(host.lengths.shape[1]),
        "mazes": mazes,
    }
