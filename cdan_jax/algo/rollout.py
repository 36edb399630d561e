"""The trainer's rollout: L steps of a vmapped env batch under the current policy -> `Transition`."""

from __future__ import annotations

from typing import Any, Callable, Optional

import flax.struct
import jax
import jax.numpy as jnp

from cdan_jax.agent.networks import Networks, gaussian_log_prob, sample_action
from cdan_jax.runfiles import MAZE_METRIC_PREFIX, REWARD_PER_STEP, REWARD_PREFIX, maze_curve_names

PROGRESS_KEY = f"{REWARD_PREFIX}progress"


@flax.struct.dataclass
class Transition:
    """A rollout of N envs. Time-major ``[L, N, ...]`` as it leaves `rollout`; `batch_major`
    gives the windows' layout ``[N, L, ...]`` (buffer, discriminator, self-correction).

    ``obs`` is the observation the action was taken on; ``final_obs`` the next observation
    before any auto-reset (the real next state s_t of eq. 4, GAE's truncation bootstrap).
    """

    obs: jax.Array  # [L, N, O] raw (unnormalised)
    action: jax.Array  # [L, N, A]
    log_prob: jax.Array  # [L, N]
    value: jax.Array  # [L, N]
    reward: jax.Array  # [L, N]
    done: jax.Array  # [L, N]
    truncation: jax.Array  # [L, N]
    final_obs: jax.Array  # [L, N, O] raw
    success: jax.Array  # [L, N]
    fell: jax.Array  # [L, N]
    nan: jax.Array  # [L, N]
    overflow: jax.Array  # [L, N] wall-slot overflow
    state_pred: Optional[jax.Array] = None  # [L, N, S] the state head's prediction (None: no head)
    maze: Optional[jax.Array] = None  # [L, N] int32, the maze each env was in when it acted
    # {term: [L, N]} the env's reward terms (``reward/<term>`` of its metrics); they sum to ``reward``.
    # Logged only (`episode_metrics`, `maze_metrics`), never stored in the memory (`make_windows`
    # picks its fields)
    reward_terms: Optional[dict] = None
    missed_contact: Optional[jax.Array] = None  # [L, N] spheres on a wall box no slot held (one-slot layouts)
    missed_depth: Optional[jax.Array] = None  # [L, N] metres, the deepest such overlap (0: none)

    @property
    def progress(self) -> jax.Array:
        """[L, N] the progress reward term (``reward/progress``)."""
        return self.reward_terms[PROGRESS_KEY]

    def envs(self, index) -> "Transition":
        """The envs ``index`` (a slice or an index array) of a time-major rollout."""
        return jax.tree.map(lambda x: x[:, index], self)

    def batch_major(self) -> "Transition":
        """[L, N, ...] -> [N, L, ...]."""
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), self)


def rollout(networks: Networks, env, normalize: Callable[[jax.Array], jax.Array], params: Any,
            env_state, key: jax.Array, length: int):
    """``length`` steps of the envs in ``env_state`` (auto-reset) -> (final env state, Transition [L, N]).

    Actions are sampled from the policy on ``normalize(obs)`` (the rollout-time statistics,
    which PPO's log-prob ratio and the values must then reuse).
    """

    def step(state, k):
        obs_n = normalize(state.obs)
        out = networks.policy_apply(params["policy"], obs_n)
        action = sample_action(k, out)
        value, state_pred = networks.value_and_state_apply(params, obs_n)
        nxt = jax.vmap(env.step)(state, action)
        tr = Transition(
            obs=state.obs, action=action, log_prob=gaussian_log_prob(out.mean, out.log_std, action),
            value=value,
            reward=nxt.reward, done=nxt.done, truncation=nxt.info["truncation"],
            final_obs=nxt.info["final_obs"],
            success=nxt.metrics["success"], fell=nxt.metrics["fell"], nan=nxt.metrics["nan"],
            overflow=nxt.metrics["wall/slot_overflow"], state_pred=state_pred, maze=state.info["maze_index"],
            reward_terms={k: v for k, v in nxt.metrics.items() if k.startswith(REWARD_PREFIX)},
            missed_contact=nxt.metrics.get("wall/missed_contact"), missed_depth=nxt.metrics.get("wall/missed_depth"))
        return nxt, tr

    return jax.lax.scan(step, env_state, jax.random.split(key, length))


def episode_metrics(tr: Transition, episode_return: jax.Array):
    """Episode statistics of a time-major rollout -> (running return [N] after it, metrics).

    ``episode_return`` [N] is each env's undiscounted return so far in its current episode. Each
    reward term is logged as its mean per step, ``reward/<term>`` (the terms sum to
    ``env/reward_per_step``).
    """

    def ep_step(acc, x):
        r, d = x
        acc = acc + r
        return acc * (1.0 - d), acc * d

    ep_return, finished = jax.lax.scan(ep_step, episode_return, (tr.reward, tr.done))
    n_done = jnp.sum(tr.done)
    terms = {k: jnp.mean(v) for k, v in (tr.reward_terms or {}).items()}
    return ep_return, terms | {
        "episode/return": jnp.sum(finished) / jnp.maximum(n_done, 1.0),
        "episode/count": n_done,
        "episode/success": jnp.sum(tr.success) / jnp.maximum(n_done, 1.0),
        "episode/fell": jnp.sum(tr.fell) / jnp.maximum(n_done, 1.0),
        "env/nan_steps": jnp.sum(tr.nan),
        "env/slot_overflow": jnp.mean(tr.overflow),
        # spheres per env step on a wall box that no slot held, and the deepest such overlap in the
        # rollout (`ContinualAntMaze.missed_contacts`); only one-slot layouts count them
        **({} if tr.missed_contact is None else {"env/missed_contact": jnp.mean(tr.missed_contact),
                                                 "env/missed_depth_max": jnp.max(tr.missed_depth)}),
        REWARD_PER_STEP: jnp.mean(tr.reward),
        "env/progress_per_step": jnp.mean(tr.progress),
    }


def maze_metrics(tr: Transition, names) -> dict:
    """Per-maze statistics of a time-major rollout [L, N] whose ``maze`` is set, one scalar each:
    ``maze/<name>/progress_per_step`` (the progress reward per step taken in that maze) and
    ``maze/<name>/success`` (successes per episode ended there). NaN for a maze with no step
    (not in the stage yet) or no ended episode: a gap in the curves, not a 0.

    The batch-wide ``env/progress_per_step`` averages the stage's mazes; these show which one
    learns, e.g. a maze that stays flat at its own stage while the others improve.
    """
    out = {}
    for k, name in enumerate(maze_curve_names(names)):  # a maze listed twice keeps one curve per entry
        here = (tr.maze == k).astype(jnp.float32)
        n, ended = jnp.sum(here), jnp.sum(here * tr.done)
        progress = jnp.sum(here * tr.progress) / jnp.maximum(n, 1.0)
        success = jnp.sum(here * tr.success) / jnp.maximum(ended, 1.0)
        out[f"{MAZE_METRIC_PREFIX}{name}/progress_per_step"] = jnp.where(n > 0, progress, jnp.nan)
        out[f"{MAZE_METRIC_PREFIX}{name}/success"] = jnp.where(ended > 0, success, jnp.nan)
    return out
