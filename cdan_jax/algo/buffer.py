"""Device-resident buffer of trajectory windows (the self-correction memory M).

The memory of the paper (Algorithm 1, ``M <- M u {tau}``) holds fixed-length windows of
experience together with the physics state at the window's first step, so that a second set of
envs can be reset to exactly that state and the current policy rolled out from it (the
authors' code, ``cppo2/memory.py``: 10000 windows, 100 steps each, 64 sampled per update).
It fills from slot 0; once full, :func:`buffer_insert` overwrites the oldest window (a ring) and
:func:`buffer_insert_random` a random one (the authors' ``EpiMemory``; ``memory_eviction``).

Everything here is a pure function of pytrees with static shapes: no host syncs, no Python
branching on array values, so every function can be called inside the trainer's jitted update.
"""

from __future__ import annotations

import flax.struct
from typing import Optional

import jax
import jax.numpy as jnp


@flax.struct.dataclass
class Window:
    """One trajectory window. In a batch every field gets a leading ``[N]`` axis.

    Attributes:
        qpos: ``[nq]`` physics state at the window's first step (before its first action).
        qvel: ``[nv]``.
        maze_index: ``[]`` int32, which maze (task) the window was collected in.
        context: ``[C]`` float32, the full context vector (maze one-hot + random part).
        step_count: ``[]`` int32, the env's episode step counter at the window start, so a
            replay from ``qpos/qvel`` sees the same time limit.
        real_states: ``[L, S]`` real states the discriminator may see (next state ``s_t``
            after each action). The policy's predicted states are not kept: self-correction
            replays the window and predicts them anew (a stored copy, never read, was removed
            on 2026-12-25: 116 MB per seed at the default capacity).
        actions: ``[L, A]``.
        rewards: ``[L]``.
        mask: ``[L]`` float32, 1 for steps inside the episode the window started in (up to and
            including the step where it ended), 0 after. See :func:`window_mask`.
        discounted_return: ``[]`` ``sum_t gamma^t * rewards[t] * mask[t]``.
        window_id: ``[]`` int32, a unique id (global counter in the trainer).
        qacc_warmstart: ``[nv]`` or None: the solver's warm start at the window's first step.
            With one Newton iteration the next state depends on it, so an exact replay
            needs it (``ContinualAntMaze.reset_from_physics``).
    """

    qpos: jax.Array
    qvel: jax.Array
    maze_index: jax.Array
    context: jax.Array
    step_count: jax.Array
    real_states: jax.Array
    actions: jax.Array
    rewards: jax.Array
    mask: jax.Array
    discounted_return: jax.Array
    window_id: jax.Array
    qacc_warmstart: Optional[jax.Array] = None


@flax.struct.dataclass
class WindowBuffer:
    """Fixed-capacity buffer of :class:`Window` s: the self-correction memory. Once full, new
    windows overwrite the oldest (:func:`buffer_insert`, ring eviction) or random slots
    (:func:`buffer_insert_random`, the default ``memory_eviction``).

    Attributes:
        data: a :class:`Window` whose every field has a leading ``[capacity]`` axis.
        insert_pos: ``[]`` int32, next slot to write: with ring eviction the oldest entry once the
            buffer is full; with random eviction ``size % capacity`` (0 once full, unused then).
        size: ``[]`` int32, number of filled slots, ``<= capacity``. Filled slots are always
            ``0 .. size-1`` (both evictions fill from slot 0 and never leave holes).
        capacity: static Python int.
    """

    data: Window
    insert_pos: jax.Array
    size: jax.Array
    capacity: int = flax.struct.field(pytree_node=False)


def _scatter(data: Window, slots: jax.Array, windows: Window) -> Window:
    """``data[slots[i]] = windows[i]`` in every field; a slot of ``capacity`` or more is dropped."""
    return jax.tree_util.tree_map(lambda d, w: d.at[slots].set(w.astype(d.dtype), mode="drop"), data, windows)


def discounted_return(rewards: jax.Array, mask: jax.Array, gamma: float) -> jax.Array:
    """``sum_t gamma^t * rewards[..., t] * mask[..., t]``.

    Args:
        rewards: ``[..., L]``.
        mask: ``[..., L]`` (0/1, float or bool).
        gamma: discount factor (Python float or scalar array).

    Returns:
        ``[...]`` discounted return of each window, counted from the window's first step.
    """
    length = rewards.shape[-1]
    discounts = jnp.asarray(gamma, rewards.dtype) ** jnp.arange(length, dtype=rewards.dtype)
    return jnp.sum(rewards * mask.astype(rewards.dtype) * discounts, axis=-1)


def window_mask(dones: jax.Array) -> jax.Array:
    """1 up to and including the first done, 0 after.

    Steps after the first ``done`` belong to the next episode (the env auto-resets), so they
    must not count towards this window's return nor its discriminator pooling.

    Args:
        dones: ``[..., L]`` bool or 0/1 float.

    Returns:
        ``[..., L]`` float32 mask.
    """
    d = (dones > 0).astype(jnp.int32)
    # Number of dones strictly before step t: exclusive cumsum. Zero means still in the episode.
    dones_before = jnp.cumsum(d, axis=-1) - d
    return (dones_before == 0).astype(jnp.float32)


def buffer_init(example: Window, capacity: int) -> WindowBuffer:
    """An empty buffer (all zeros, ``size == 0``) shaped like ``example``.

    Args:
        example: an unbatched :class:`Window` (only shapes and dtypes are used).
        capacity: number of slots (static).
    """
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return WindowBuffer(
        data=data,
        insert_pos=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        capacity=capacity,
    )


def buffer_insert(
    buf: WindowBuffer, windows: Window, valid: jax.Array | None = None
) -> WindowBuffer:
    """Ring insertion of a batch of windows.

    The valid windows are written, in batch order, to consecutive slots starting at
    ``insert_pos`` (mod capacity); invalid ones are skipped without leaving holes.

    If more than ``capacity`` windows are valid, only the LAST ``capacity`` valid ones survive
    (exactly as if they had been inserted one by one). The earlier ones are dropped before the
    scatter rather than overwritten by it, so no two rows ever target the same slot (scatter
    order with duplicate indices is unspecified in XLA, on GPU in particular).
    ``insert_pos`` always advances by ``n_valid`` (mod capacity), so after the call it points
    at the oldest surviving entry once the buffer is full.

    Args:
        buf: the buffer.
        windows: a :class:`Window` with leading ``[N]``.
        valid: ``[N]`` bool, or None for all valid.

    Returns:
        The updated buffer; ``size = min(size + n_valid, capacity)``.
    """
    cap = buf.capacity
    n = jax.tree_util.tree_leaves(windows)[0].shape[0]
    if valid is None:
        valid = jnp.ones((n,), bool)
    valid = valid.astype(bool)
    # 0-based rank of each valid window among the valid ones.
    rank = jnp.cumsum(valid.astype(jnp.int32)) - 1
    n_valid = jnp.sum(valid.astype(jnp.int32))
    keep = valid & (rank >= n_valid - cap)
    slots = (buf.insert_pos + rank) % cap
    # Rows that are not kept go to an out-of-range slot, dropped by the scatter.
    slots = jnp.where(keep, slots, cap).astype(jnp.int32)
    data = _scatter(buf.data, slots, windows)
    return buf.replace(
        data=data,
        insert_pos=((buf.insert_pos + n_valid) % cap).astype(jnp.int32),
        size=jnp.minimum(buf.size + n_valid, cap).astype(jnp.int32),
    )


def buffer_insert_random(buf: WindowBuffer, windows: Window, key: jax.Array,
                         valid: jax.Array | None = None) -> WindowBuffer:
    """Insertion with random eviction, the authors' self-correction memory (``EpiMemory.set`` in
    ``cppo2/memory.py``): while the buffer has free slots, valid windows fill them in batch order
    (as :func:`buffer_insert`); once it is full, each further valid window overwrites a uniformly
    random slot. A window so survives ``n`` later inserts with probability ``(1 - 1/capacity)^n``
    instead of the ring's cliff at ``capacity``, so a memory of the earlier stages outlives a stage.

    One batch's victims are distinct and among the slots filled before the call (a batch never
    overwrites itself, and no two rows scatter to one slot). Inserting one by one could, with
    probability about ``N / capacity``, hit one slot twice; the difference is that small. A batch
    with more valid windows than free plus filled slots keeps its first ones (the ring keeps its
    last); the config refuses ``buffer_insert > buffer_capacity``, so the trainer never meets it.

    Args:
        buf: the buffer.
        windows: a :class:`Window` with leading ``[N]``.
        key: PRNG key for the victims.
        valid: ``[N]`` bool, or None for all valid.

    Returns:
        The updated buffer; ``size = min(size + n_valid, capacity)``, ``insert_pos = size % capacity``.
    """
    cap = buf.capacity
    n = jax.tree_util.tree_leaves(windows)[0].shape[0]
    valid = jnp.ones((n,), bool) if valid is None else valid.astype(bool)
    rank = jnp.cumsum(valid.astype(jnp.int32)) - 1
    n_valid = jnp.sum(valid.astype(jnp.int32))
    free = cap - buf.size
    # a uniformly random order of the slots filled before this call (the free ones sort last)
    u = jnp.where(jnp.arange(cap) < buf.size, jax.random.uniform(key, (cap,)), 2.0)
    victims = jnp.argsort(u).astype(jnp.int32)
    j = rank - free  # 0-based among the windows that find no free slot
    slots = jnp.where(rank < free, buf.size + rank, victims[jnp.clip(j, 0, cap - 1)])
    ok = valid & ((rank < free) | (j < buf.size))  # more than the filled slots: the rest are dropped
    slots = jnp.where(ok, slots, cap).astype(jnp.int32)
    data = _scatter(buf.data, slots, windows)
    size = jnp.minimum(buf.size + n_valid, cap).astype(jnp.int32)
    return buf.replace(data=data, insert_pos=(size % cap).astype(jnp.int32), size=size)


def insert_with_eviction(buf: WindowBuffer, windows: Window, eviction: str,
                         key: jax.Array | None = None) -> WindowBuffer:
    """:func:`buffer_insert` (``eviction="ring"``) or :func:`buffer_insert_random` (``"random"``,
    which needs ``key``): ``TrainConfig.memory_eviction``."""
    if eviction == "ring":
        return buffer_insert(buf, windows)
    if eviction == "random":
        return buffer_insert_random(buf, windows, key)
    raise ValueError(f"unknown memory eviction {eviction!r}")


def past_stage_share(buf: WindowBuffer, first_window_id: jax.Array) -> jax.Array:
    """[] the share of the filled slots whose window id is below ``first_window_id`` (stored
    before the current stage began): what self-correction can still correct towards."""
    filled = jnp.arange(buf.capacity) < buf.size
    return jnp.sum(filled & (buf.data.window_id < first_window_id)) / jnp.maximum(buf.size, 1)


def buffer_sample(
    buf: WindowBuffer, key: jax.Array, batch_size: int
) -> tuple[jax.Array, Window, jax.Array]:
    """Uniform sampling with replacement over the filled slots ``0 .. size-1``.

    Args:
        buf: the buffer.
        key: PRNG key.
        batch_size: static number of windows to draw.

    Returns:
        ``(indices [B] int32, windows Window[B], valid [B] bool)``. When ``size == 0`` the
        indices are all 0 (slot 0 holds zeros, so the windows are finite) and ``valid`` is all
        False; callers must mask their losses with ``valid``.
    """
    # maxval >= 1 so that an empty buffer still gives a well-defined index 0.
    indices = jax.random.randint(
        key, (batch_size,), 0, jnp.maximum(buf.size, 1), dtype=jnp.int32
    )
    windows = jax.tree_util.tree_map(lambda d: d[indices], buf.data)
    valid = jnp.broadcast_to(buf.size > 0, (batch_size,))
    return indices, windows, valid


def buffer_replace(
    buf: WindowBuffer, indices: jax.Array, windows: Window, replace: jax.Array
) -> WindowBuffer:
    """Overwrite slots ``indices[i]`` with ``windows[i]`` where ``replace[i]`` is True.

    Used by self-correction: where the new rollout from a stored start state is at least as
    good as the stored window, the memory entry is replaced by the new one.

    Duplicate indices: the LAST replacing row wins (as a sequential loop would do). Earlier
    rows with the same index are dropped before the scatter (an O(M^2) comparison, cheap for
    M ~ 64), so the result is deterministic on every backend. ``size`` and ``insert_pos`` are
    unchanged; indices outside ``[0, capacity)`` are dropped.

    Args:
        buf: the buffer.
        indices: ``[M]`` int slots (typically from :func:`buffer_sample`).
        windows: a :class:`Window` with leading ``[M]``.
        replace: ``[M]`` bool.
    """
    cap = buf.capacity
    m = indices.shape[0]
    indices = indices.astype(jnp.int32)
    replace = replace.astype(bool)
    pos = jnp.arange(m)
    # overwritten_later[i]: some j > i with the same slot also replaces.
    overwritten_later = jnp.any(
        (indices[:, None] == indices[None, :]) & replace[None, :] & (pos[None, :] > pos[:, None]),
        axis=1,
    )
    write = replace & ~overwritten_later & (indices >= 0) & (indices < cap)
    slots = jnp.where(write, indices, cap)
    data = _scatter(buf.data, slots, windows)
    return buf.replace(data=data)
