"""Self-correction's memory update and window building, on hand-made inputs (no env, no compile of the trainer)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdan_jax.algo import buffer as buffer_lib
from cdan_jax.algo.rollout import Transition
from cdan_jax.algo.self_correction import Replay, make_windows, memory_replacement, update_memory
from cdan_jax.algo.trainer import memory_replacement as trainer_memory_replacement

L, S = 3, 2


def windows(ids) -> buffer_lib.Window:
    """Windows [N] whose every field holds its id (so any mixed-up field shows)."""
    ids = jnp.asarray(ids, jnp.float32)
    f = lambda *shape: jnp.broadcast_to(ids.reshape((-1,) + (1,) * len(shape)), (ids.shape[0],) + shape)
    i = ids.astype(jnp.int32)
    return buffer_lib.Window(
        qpos=f(4), qvel=f(3), maze_index=i, context=f(2), step_count=i, real_states=f(L, S), actions=f(L, 1), rewards=f(L), mask=f(L), discounted_return=ids,
        window_id=i, qacc_warmstart=f(3))


def assert_rows(buf: buffer_lib.WindowBuffer, expected_ids):
    """Every field of every slot holds the expected id."""
    for path, x in jax.tree_util.tree_leaves_with_path(buf.data):
        x = np.asarray(x, np.float64).reshape(len(expected_ids), -1)
        for slot, want in enumerate(expected_ids):
            np.testing.assert_array_equal(x[slot], want, err_msg=f"{jax.tree_util.keystr(path)} slot {slot}")


@pytest.mark.parametrize("rule, replaced", [("beaten", [True, True, False, False]),
                                            ("ended", [False, True, False, False])])
def test_update_memory_replaces_beaten_windows_then_inserts_fresh_ones(rule, replaced):
    buf = buffer_lib.buffer_insert(buffer_lib.buffer_init(jax.tree.map(lambda x: x[0], windows([0])), 6),
                                   windows([1, 2, 3, 4]))  # slots 0..3 hold ids 1..4
    slots = jnp.array([2, 0, 3, 1])  # replayed stored ids 3, 1, 4, 2
    replay = Replay(slots=slots, stored=windows([3, 1, 4, 2]), valid=jnp.array([True, True, True, False]),
                    env_state=None)
    replayed = windows([103, 101, 104, 102])  # the new rollouts from those starts
    done = jnp.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 1]], jnp.float32)
    # slot 3 (id 4): the stored window beats the new one -> kept; slot 1: invalid -> untouched
    better = jnp.array([False, False, True, False])
    np.testing.assert_array_equal(memory_replacement(better, replay.valid, done, rule), replaced)
    buf, m = update_memory(buf, replay, replayed, done, better, windows([201, 202]), rule, eviction="ring")
    kept = {2: 103 if replaced[0] else 3, 0: 101 if replaced[1] else 1}
    assert_rows(buf, [kept[0], 2, kept[2], 4, 201, 202])
    assert int(buf.size) == 6 and int(buf.insert_pos) == 0
    assert float(m["sc/replaced"]) == sum(replaced)
    assert float(m["sc/rate"]) == pytest.approx(1 / 3)
    assert float(m["sc/buffer_size"]) == 6
    # the returns over the valid replays only (the last row is invalid)
    assert float(m["sc/new_return"]) == pytest.approx(np.mean([103, 101, 104]))
    assert float(m["sc/stored_return"]) == pytest.approx(np.mean([3, 1, 4]))


def test_memory_replacement_is_reexported_by_the_trainer():
    assert trainer_memory_replacement is memory_replacement


def test_make_windows_cuts_mask_and_return_at_the_first_episode_end():
    N, O, gamma = 2, 4, 0.5
    z = lambda *shape: jnp.zeros((N, L) + shape)
    final_obs = jnp.arange(N * L * O, dtype=jnp.float32).reshape(N, L, O)
    tr = Transition(obs=z(O), action=z(1) + 7, log_prob=z(), value=z(), reward=jnp.ones((N, L)),
                    done=jnp.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]), truncation=z(), final_obs=final_obs,
                    success=z(), fell=z(), nan=z(), overflow=z(), state_pred=z(S) + 3)
    starts = dict(qpos=jnp.ones((N, 4)), qvel=jnp.ones((N, 3)), maze_index=jnp.array([1, 0]),
                  context=jnp.ones((N, 2)), step_count=jnp.array([5, 6]), qacc_warmstart=jnp.ones((N, 3)))
    w = make_windows(starts, tr, S, gamma, jnp.array([10, 11]))
    np.testing.assert_array_equal(w.mask, [[1, 1, 0], [1, 1, 1]])
    np.testing.assert_allclose(w.discounted_return, [1 + gamma, 1 + gamma + gamma ** 2])
    np.testing.assert_array_equal(w.real_states, final_obs[..., :S])
    assert not hasattr(w, "pred_states")  # predictions are made anew on replay, never stored
    np.testing.assert_array_equal(w.actions, 7.0)
    np.testing.assert_array_equal(w.window_id, [10, 11])
    np.testing.assert_array_equal(w.step_count, [5, 6])
