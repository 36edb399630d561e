"""Tests for cdan_jax.algo.buffer: ring order, valid skipping, overflow, sampling, replacement."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdan_jax.algo.buffer import (
    Window,
    buffer_init,
    buffer_insert,
    buffer_insert_random,
    buffer_replace,
    buffer_sample,
    discounted_return,
    window_mask,
)

NQ, NV, C, L, S, A = 3, 2, 4, 6, 5, 2

# Each field gets a distinct offset so a misrouted field (e.g. qvel written into qpos) shows.
OFFSETS = dict(
    qpos=0.1, qvel=0.2, maze_index=1, context=0.3, step_count=2, real_states=0.4, actions=0.6, rewards=0.7, mask=0.8, discounted_return=0.9, window_id=0,
)


def make_windows(ids):
    """Windows [N] whose every field is id*10 + field offset (ints: id*10 + int offset).

    Built with host numpy so the tests compile only the buffer functions themselves.
    """
    ids = np.asarray(ids, np.int32)
    n = ids.shape[0]
    f = ids.astype(np.float32) * 10.0

    def full(shape, off):
        return np.broadcast_to(
            (f + np.float32(off)).reshape((n,) + (1,) * len(shape)), (n,) + shape
        ).copy()

    return Window(
        qpos=full((NQ,), OFFSETS["qpos"]),
        qvel=full((NV,), OFFSETS["qvel"]),
        maze_index=ids * 10 + OFFSETS["maze_index"],
        context=full((C,), OFFSETS["context"]),
        step_count=ids * 10 + OFFSETS["step_count"],
        real_states=full((L, S), OFFSETS["real_states"]),
        actions=full((L, A), OFFSETS["actions"]),
        rewards=full((L,), OFFSETS["rewards"]),
        mask=full((L,), OFFSETS["mask"]),
        discounted_return=f + np.float32(OFFSETS["discounted_return"]),
        window_id=ids,
    )


def example_window():
    return jax.tree_util.tree_map(lambda x: x[0], make_windows([0]))


def assert_slots(buf, expected_ids):
    """Slot i holds window expected_ids[i] in EVERY field (None = untouched zeros)."""
    data = jax.tree_util.tree_map(np.asarray, buf.data)
    assert len(expected_ids) == buf.capacity
    for slot, wid in enumerate(expected_ids):
        got = jax.tree_util.tree_map(lambda d: d[slot], data)
        if wid is None:
            want = jax.tree_util.tree_map(np.zeros_like, got)
        else:
            want = jax.tree_util.tree_map(lambda x: x[0], make_windows([wid]))
        for name in OFFSETS:
            np.testing.assert_allclose(
                getattr(got, name), getattr(want, name), err_msg=f"slot {slot} field {name}"
            )
            assert getattr(got, name).dtype == getattr(want, name).dtype, name


insert = jax.jit(buffer_insert)
insert_random = jax.jit(buffer_insert_random)
replace = jax.jit(buffer_replace)
sample = jax.jit(buffer_sample, static_argnums=2)


def test_init_dtypes_and_shapes():
    buf = buffer_init(example_window(), 5)
    assert buf.capacity == 5
    assert int(buf.size) == 0 and int(buf.insert_pos) == 0
    assert buf.data.qpos.shape == (5, NQ)
    assert buf.data.real_states.shape == (5, L, S)
    assert buf.data.maze_index.dtype == jnp.int32
    assert buf.data.window_id.dtype == jnp.int32
    assert buf.data.rewards.dtype == jnp.float32


def test_ring_wraparound_every_field():
    buf = buffer_init(example_window(), 5)
    buf = insert(buf, make_windows([0, 1, 2]))
    assert_slots(buf, [0, 1, 2, None, None])
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    buf = insert(buf, make_windows([3, 4, 5]))
    assert_slots(buf, [5, 1, 2, 3, 4])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 1
    buf = insert(buf, make_windows([6, 7, 8]))
    # ring order: slots 1,2,3 get 6,7,8; slot 4 still holds 4, slot 0 holds 5.
    assert_slots(buf, [5, 6, 7, 8, 4])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 4


def test_valid_mask_skips_without_holes():
    buf = buffer_init(example_window(), 5)
    buf = insert(buf, make_windows([0, 1, 2, 3, 4]), jnp.array([True, False, True, False, True]))
    assert_slots(buf, [0, 2, 4, None, None])
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    # wrap with skipping: 3 valid of 4 -> slots 3, 4, 0.
    buf = insert(buf, make_windows([10, 11, 12, 13]), jnp.array([False, True, True, True]))
    assert_slots(buf, [13, 2, 4, 11, 12])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 1
    # nothing valid: a no-op.
    buf2 = insert(buf, make_windows([20, 21]), jnp.array([False, False]))
    assert_slots(buf2, [13, 2, 4, 11, 12])
    assert int(buf2.size) == 5 and int(buf2.insert_pos) == 1


def test_insert_more_than_capacity():
    buf = buffer_init(example_window(), 5)
    buf = insert(buf, make_windows([0, 1, 2]))
    # 8 valid windows into capacity 5 at pos 3: the last 5 (13..17) survive, as if inserted
    # one by one: rank r goes to slot (3 + r) % 5 -> 13@1, 14@2, 15@3, 16@4, 17@0.
    buf = insert(buf, make_windows(list(range(10, 18))))
    assert_slots(buf, [17, 13, 14, 15, 16])
    assert int(buf.size) == 5 and int(buf.insert_pos) == (3 + 8) % 5
    # Same with a validity mask: valid ids 20,22,23,25,26,27,29 (7 valid); last 5 survive:
    # 23,25,26,27,29 with ranks 2..6 -> slots (1+r)%5 = 3,4,0,1,2.
    ids = list(range(20, 30))
    valid = jnp.array([i in (20, 22, 23, 25, 26, 27, 29) for i in ids])
    buf = insert(buf, make_windows(ids), valid)
    assert_slots(buf, [26, 27, 29, 23, 25])
    assert int(buf.size) == 5 and int(buf.insert_pos) == (1 + 7) % 5


def test_sample_only_filled_slots():
    buf = buffer_init(example_window(), 5)
    buf = insert(buf, make_windows([7, 9]))
    idx, win, valid = sample(buf, jax.random.PRNGKey(0), 4000)
    idx = np.asarray(idx)
    assert idx.dtype == np.int32 and idx.shape == (4000,)
    assert set(np.unique(idx)) == {0, 1}
    # roughly uniform
    assert 0.45 < np.mean(idx == 0) < 0.55
    assert np.all(np.asarray(valid))
    np.testing.assert_array_equal(np.asarray(win.window_id), np.where(idx == 0, 7, 9))
    np.testing.assert_allclose(np.asarray(win.qpos[:, 0]), np.where(idx == 0, 70.1, 90.1), rtol=1e-6)


def test_sample_empty_buffer():
    buf = buffer_init(example_window(), 5)
    idx, win, valid = sample(buf, jax.random.PRNGKey(1), 8)
    np.testing.assert_array_equal(np.asarray(idx), 0)
    assert not np.any(np.asarray(valid))
    for leaf in jax.tree_util.tree_leaves(win):
        assert leaf.shape[0] == 8
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_replace_with_mask_and_duplicates():
    buf = buffer_init(example_window(), 5)
    buf = insert(buf, make_windows([0, 1, 2, 3, 4]))
    # slot 3 not replaced; slot 1 replaced twice -> last writer (42) wins; slot 4 by 43.
    buf = replace(
        buf,
        jnp.array([1, 3, 1, 4], jnp.int32),
        make_windows([40, 41, 42, 43]),
        jnp.array([True, False, True, True]),
    )
    assert_slots(buf, [0, 42, 2, 3, 43])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 0
    # A later duplicate that does NOT replace must not block the earlier one.
    buf = replace(
        buf, jnp.array([2, 2], jnp.int32), make_windows([50, 51]), jnp.array([True, False])
    )
    assert_slots(buf, [0, 42, 50, 3, 43])


def test_sample_then_replace_roundtrip():
    buf = buffer_init(example_window(), 5)
    buf = insert(buf, make_windows([0, 1, 2]))
    idx, win, valid = sample(buf, jax.random.PRNGKey(3), 6)
    new = make_windows(np.asarray(win.window_id) + 100)
    buf = replace(buf, idx, new, valid)
    got = set(np.asarray(buf.data.window_id[:3]).tolist())
    sampled = set(np.asarray(idx).tolist())
    for s in range(3):
        assert (int(buf.data.window_id[s]) >= 100) == (s in sampled)
    assert len(got) == 3
    np.testing.assert_array_equal(np.asarray(buf.data.window_id[3:]), 0)


def test_window_mask_hand_values():
    dones = jnp.array(
        [
            [0, 0, 1, 0, 1, 0],
            [0, 0, 0, 0, 0, 0],
            [1, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 1],
        ],
        bool,
    )
    want = np.array(
        [
            [1, 1, 1, 0, 0, 0],
            [1, 1, 1, 1, 1, 1],
            [1, 0, 0, 0, 0, 0],
            [1, 1, 1, 1, 1, 1],
        ],
        np.float32,
    )
    got = jax.jit(window_mask)(dones)
    assert got.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(got), want)
    # float dones work too
    np.testing.assert_array_equal(np.asarray(window_mask(dones.astype(jnp.float32))), want)


def test_discounted_return_hand_values():
    rewards = jnp.array([[1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0]])
    mask = jnp.array([[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    got = jax.jit(discounted_return, static_argnums=2)(rewards, mask, 0.5)
    # 1 + 0.5*2 + 0.25*3 = 2.75 ; 1 + 0.5 + 0.25 + 0.125 = 1.875
    np.testing.assert_allclose(np.asarray(got), [2.75, 1.875], rtol=1e-6)
    got = discounted_return(rewards, mask, jnp.float32(0.9))
    np.testing.assert_allclose(np.asarray(got), [1 + 1.8 + 0.81 * 3, 1 + 0.9 + 0.81 + 0.729], rtol=1e-6)


@pytest.mark.parametrize("capacity", [1, 4])
def test_small_capacities(capacity):
    buf = buffer_init(example_window(), capacity)
    for start in range(0, 9, 3):
        buf = insert(buf, make_windows([start, start + 1, start + 2]))
    # 9 windows inserted in order: the last `capacity` survive in ring order.
    want = [None] * capacity
    for k in range(9):
        want[k % capacity] = k
    assert_slots(buf, want)
    assert int(buf.size) == capacity and int(buf.insert_pos) == 9 % capacity


# ---------------------------------------------------------------------- random eviction (the authors')
def _ids(buf):
    return [int(i) for i in np.asarray(buf.data.window_id)]


def test_random_eviction_fills_like_the_ring_then_overwrites_random_slots():
    key = jax.random.PRNGKey(0)
    buf = buffer_init(example_window(), 6)
    # not full: consecutive slots in batch order, invalid ones skipped (as the ring)
    buf = insert_random(buf, make_windows([0, 1, 2, 3]), key, jnp.array([True, False, True, True]))
    assert_slots(buf, [0, 2, 3, None, None, None])
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    # crossing full: 3 free slots take 10, 11, 12; 13 and 14 overwrite two distinct slots of 0, 2, 3
    buf = insert_random(buf, make_windows([10, 11, 12, 13, 14]), jax.random.PRNGKey(1))
    ids = _ids(buf)
    assert ids[3:] == [10, 11, 12] and int(buf.size) == 6 and int(buf.insert_pos) == 0
    assert sorted(ids[:3]).count(13) == 1 and ids[:3].count(14) == 1
    kept = [i for i in ids[:3] if i not in (13, 14)]
    assert len(kept) == 1 and kept[0] in (0, 2, 3)
    # every field moved with its id: slot k holds window ids[k] everywhere
    assert_slots(buf, ids)
    # full: exactly the batch's valid windows land, once each, over distinct slots
    before = ids
    buf = insert_random(buf, make_windows([20, 21, 22]), jax.random.PRNGKey(2), jnp.array([True, False, True]))
    after = _ids(buf)
    assert after.count(20) == 1 and after.count(21) == 0 and after.count(22) == 1
    assert sum(a != b for a, b in zip(after, before)) == 2
    assert_slots(buf, after)


def test_random_eviction_is_uniform_and_keeps_old_windows_past_capacity():
    """Over many keys each slot is the victim equally often; and after `capacity` further inserts
    the ring keeps none of the first windows while random eviction keeps about (1 - 1/cap)^cap."""
    cap = 8
    full = insert(buffer_init(example_window(), cap), make_windows(list(range(cap))))
    hits = np.zeros(cap)
    for k in range(400):
        b = insert_random(full, make_windows([100]), jax.random.PRNGKey(k))
        hits[_ids(b).index(100)] += 1
    assert hits.min() > 400 / cap * 0.5 and hits.max() < 400 / cap * 1.5, hits
    survivors = []
    for seed in range(40):
        b, ring = full, full
        for t in range(cap):
            b = insert_random(b, make_windows([100 + t]), jax.random.PRNGKey(1000 * seed + t))
            ring = insert(ring, make_windows([100 + t]))
        survivors.append(sum(i < cap for i in _ids(b)))
        assert all(i >= 100 for i in _ids(ring))
    expected = cap * (1 - 1 / cap) ** cap  # 2.75
    assert abs(np.mean(survivors) - expected) < 0.6, (np.mean(survivors), expected)
