"""Self-correction's memory M: replaying stored windows and updating the memory afterwards.

One iteration (R replay envs, L = unroll_length):
  * `prepare_replay`: sample R windows of the memory (`buffer.WindowBuffer`), reset R replay envs to their stored
    physics states (they then step beside the training envs in the same rollout);
  * the trainer rolls out, builds the replayed windows with `make_windows` and trains on eq. 5
    where the stored return beats the new one (`cdan_losses.self_correction_mask`);
  * `update_memory`: replace the stored windows the new rollout beat (`memory_replacement`),
    then insert fresh windows of the training envs.
Every `buffer.Window` the trainer stores is built by `make_windows`.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from cdan_jax.algo import buffer as buffer_lib
from cdan_jax.algo.rollout import Transition

# the fields of a Window that describe its start (what a replay env is reset to)
START_FIELDS = ("qpos", "qvel", "maze_index", "context", "step_count", "qacc_warmstart")


@flax.struct.dataclass
class Replay:
    """R stored windows drawn for replay and the envs reset to their starts."""

    slots: jax.Array  # [R] int32 buffer slots they came from
    stored: buffer_lib.Window  # [R] (an empty buffer's rows hold a training env's start instead)
    valid: jax.Array  # [R] bool, the slot was filled: only these rows enter a loss or the memory
    env_state: Any  # brax State [R], reset to each stored window's start


def env_starts(env_state, index) -> dict[str, jax.Array]:
    """The start fields of a Window (`START_FIELDS`) for the envs ``index`` of ``env_state`` [N]."""
    ps, info = env_state.pipeline_state, env_state.info
    return dict(qpos=ps.qpos[index], qvel=ps.qvel[index], maze_index=info["maze_index"][index],
                context=info["context"][index], step_count=info["steps"][index],
                qacc_warmstart=ps.qacc_warmstart[index])


def make_windows(starts: dict[str, jax.Array], windows: Transition, state_size: int, gamma: float,
                 window_id: jax.Array) -> buffer_lib.Window:
    """Memory windows [N] from their start fields and a batch-major rollout [N, L, ...].

    The real states are the raw next observations' first ``state_size`` entries; the mask and
    the discounted return stop at the first episode end.
    """
    mask = buffer_lib.window_mask(windows.done)
    return buffer_lib.Window(
        **starts, real_states=windows.final_obs[..., :state_size], actions=windows.action, rewards=windows.reward, mask=mask,
        discounted_return=buffer_lib.discounted_return(windows.reward, mask, gamma), window_id=window_id)


def stored_observations(first_obs: jax.Array, stored: buffer_lib.Window) -> jax.Array:
    """The raw observations [R, L, O] a memory window's policy saw, from the window alone.

    An observation is the discriminator state followed by the context (`ContinualAntMaze`), and
    the window holds the state after each action (``real_states``): so step t > 0 saw
    ``real_states[t - 1]`` with the window's context. Step 0's observation is the replay env's at
    its reset to the stored start (``first_obs`` [R, O]). Exact on the window's mask (up to and
    including its episode's end); after that the envs reset, and the steps are masked out.
    """
    ctx = jnp.broadcast_to(stored.context[:, None], stored.real_states.shape[:2] + stored.context.shape[-1:])
    later = jnp.concatenate([stored.real_states[:, :-1], ctx[:, 1:]], axis=-1)
    return jnp.concatenate([first_obs[:, None], later], axis=1)


def prepare_replay(env, buffer: buffer_lib.WindowBuffer, start_state, maze_weights: jax.Array,
                   key_sample: jax.Array, key_reset: jax.Array, num_replay: int) -> Replay:
    """Samples ``num_replay`` stored windows and resets replay envs to their start states.

    Args:
      env: the `ContinualAntMaze`.
      buffer: the memory.
      start_state: the training envs' state [B] at this rollout's start; an empty buffer's rows
        (qpos with a zero quaternion) replay these envs' starts instead, never entering a loss.
      maze_weights: [n_mazes] p(T_i) of the episodes the replay envs start after an auto-reset.
    """
    R = num_replay
    slots, stored, valid = buffer_lib.buffer_sample(buffer, key_sample, R)
    B = start_state.obs.shape[0]
    fallback = env_starts(start_state, jnp.arange(R) % B)  # R may exceed B (paper preset: 8 envs, 64 replays)
    fill = lambda a, b: jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
    stored = stored.replace(**{k: fill(getattr(stored, k), v) for k, v in fallback.items()})
    env_state = jax.vmap(env.reset_from_physics)(
        stored.qpos, stored.qvel, stored.maze_index, stored.context, jax.random.split(key_reset, R),
        stored.step_count, stored.qacc_warmstart, jnp.broadcast_to(maze_weights, (R,) + maze_weights.shape))
    return Replay(slots=slots, stored=stored, valid=valid, env_state=env_state)


def replayed_windows(replay: Replay, windows: Transition, state_size: int, gamma: float) -> buffer_lib.Window:
    """The new rollout [R, L] from each replayed window's start, as a memory window (same id and start)."""
    starts = {k: getattr(replay.stored, k) for k in START_FIELDS}
    return make_windows(starts, windows, state_size, gamma, replay.stored.window_id)


def imitation_mask(better: jax.Array, stored_ids: jax.Array, first_window_id: jax.Array, scope: str) -> jax.Array:
    """Which replayed windows self-imitation learns from -> [R] bool.

    Args:
      better: [R] bool, the stored return beats the new rollout's (eq. 5's condition).
      stored_ids: [R] int32, the stored windows' ids (a replaced window keeps its start's id).
      first_window_id: [] int32, the first id stored in this stage (`StageData.first_window_id`).
      scope: "all" | "past_stages" (only windows stored before this stage: stage 1 imitates none).
    """
    if scope == "all":
        return better
    if scope != "past_stages":
        raise ValueError(f"unknown self-imitation scope {scope!r}")
    return better & (stored_ids < first_window_id)


def window_end_observations(stored: buffer_lib.Window) -> jax.Array:
    """The raw observation [R, O] after each stored window's last step inside its episode.

    That is the real state after the last masked action (the ended episode's final state where
    the episode ended inside the window) with the window's context, as in `stored_observations`.
    """
    # mask[0] is 1 in every filled slot; an empty slot's -1 wraps to L - 1, and `valid` drops it
    last = jnp.sum(stored.mask, axis=-1).astype(jnp.int32) - 1  # [R]
    state = jnp.take_along_axis(stored.real_states, last[:, None, None], axis=1)[:, 0]  # [R, S]
    return jnp.concatenate([state, stored.context], axis=-1)


def bootstrapped_window_return(stored: buffer_lib.Window, end_value: jax.Array, gamma: float,
                               episode_length: int) -> jax.Array:
    """A stored window's n-step return -> [R]: its discounted return plus gamma^n V(s_n).

    Args:
      stored: the windows [R, L]; ``discounted_return`` counts the n = sum(mask) steps inside
        the episode the window started in.
      end_value: [R] the critic's value of `window_end_observations`, in the return's units.
      episode_length: the env's time limit (0 = none).

    The bootstrap is dropped where the episode terminated inside the window (goal, fall): the
    mask ends before step L and the step counter had not reached the time limit there. An
    episode that terminated on the window's very last step cannot be told from one that went on,
    and one that terminated (goal, fall) on the step that reached the time limit cannot be told
    from a truncation; both are bootstrapped (the window stores no termination flag).
    """
    n = jnp.sum(stored.mask, axis=-1)  # [R]
    ended = n < stored.mask.shape[-1]
    truncated = (stored.step_count + n >= episode_length) if episode_length > 0 else jnp.zeros_like(ended)
    terminated = ended & ~truncated
    return stored.discounted_return + jnp.where(terminated, 0.0, gamma ** n * end_value)


def value_gate(stored: buffer_lib.Window, start_value: jax.Array, end_value: jax.Array, valid: jax.Array,
               gamma: float, episode_length: int) -> jax.Array:
    """Beyond the paper (Oh et al. 2018's R > V(s)): the windows whose bootstrapped n-step return
    beats the critic's value of their start -> [R] bool (``valid`` slots only).

    ``start_value`` and ``end_value`` [R] are in the return's units (the trainer divides out
    ``reward_scaling``).
    """
    ret = bootstrapped_window_return(stored, end_value, gamma, episode_length)
    return valid.astype(bool) & (ret > start_value)


def memory_replacement(better: jax.Array, valid: jax.Array, done: jax.Array, rule: str) -> jax.Array:
    """Which replayed memory windows the new rollout replaces -> [R] bool.

    Args:
      better: [R] bool, the stored window's return beats the new rollout's (eq. 5's condition).
      valid: [R] bool, the sampled slot was filled.
      done: [R, L] the new rollout's episode-end flags.
      rule: "beaten" (whenever the new rollout is at least as good) | "ended" (the authors' code:
        also only where the new rollout's episode ended inside the window).
    """
    replace = valid & ~better
    if rule == "ended":
        replace = replace & jnp.any(done > 0, axis=1)
    elif rule != "beaten":
        raise ValueError(f"unknown memory replacement rule {rule!r}")
    return replace


def _valid_mean(x: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean of ``x`` [R] over the rows where ``valid`` [R]; 0 where none is."""
    return jnp.sum(jnp.where(valid, x, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def update_memory(buffer: buffer_lib.WindowBuffer, replay: Replay, replayed: buffer_lib.Window,
                  replayed_done: jax.Array, better: jax.Array, fresh: buffer_lib.Window, rule: str,
                  *, eviction: str, key: jax.Array | None = None):
    """Replaces the stored windows the new rollout beat, then inserts ``fresh`` -> (buffer, metrics).

    Args:
      replay: this iteration's `Replay` (slots, stored windows, valid).
      replayed: [R] the new rollouts from the stored starts (`replayed_windows`).
      replayed_done: [R, L] their episode-end flags (the "ended" rule).
      better: [R] bool, the stored return beats the new one.
      fresh: [N] new windows of the training envs, ids already assigned.
      rule: `memory_replacement`'s rule (``TrainConfig.sc_replace``).
      eviction: where ``fresh`` goes once the memory is full (``TrainConfig.memory_eviction``):
        "ring" (over the oldest) | "random" (over a random slot, the authors' ``EpiMemory``).
      key: PRNG key of the random eviction (unused by the ring).
    """
    replaced = memory_replacement(better, replay.valid, replayed_done, rule)
    buffer = buffer_lib.buffer_replace(buffer, replay.slots, replayed, replaced)
    buffer = buffer_lib.insert_with_eviction(buffer, fresh, eviction, key)
    return buffer, {
        "sc/rate": jnp.sum(better) / jnp.maximum(jnp.sum(replay.valid), 1),
        "sc/replaced": jnp.sum(replaced).astype(jnp.float32),
        "sc/buffer_size": buffer.size.astype(jnp.float32),
        # over the valid replays only, as sc/rate (none while the memory is empty: then 0)
        "sc/new_return": _valid_mean(replayed.discounted_return, replay.valid),
        "sc/stored_return": _valid_mean(replay.stored.discounted_return, replay.valid),
    }
