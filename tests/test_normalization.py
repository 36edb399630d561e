"""The policy's input normalisation and the context: a maze's one-hot entry before and at its stage.
No env, no compile: `Trainer._normalize` on a stand-in, and the probe's statistics schedule."""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics

from benchmarks.probes.context_normalization_cpu import schedule_rows
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import TrainConfig

C = 3  # context entries: a 2-maze one-hot and one random number


def _stats_before_maze_2():
    """Statistics of a run that has only seen maze 1: obs [proprio 2, one-hot 2, random 1]."""
    rows = jnp.array([[1.0, -2.0, 1.0, 0.0, 0.5], [3.0, 2.0, 1.0, 0.0, -0.5]])
    return running_statistics.update(running_statistics.init_state(jnp.zeros(5)), rows)


@pytest.mark.parametrize("normalize_context", [True, False])
def test_normalize_context_leaves_the_context_raw_and_the_rest_as_before(normalize_context):
    stats = _stats_before_maze_2()
    env = SimpleNamespace(observation_parts=lambda: {"proprio": (0, 2), "context": (2, 2 + C)})
    fake = SimpleNamespace(config=TrainConfig(normalize_context=normalize_context, normalize_position=True), env=env)
    fake._raw_inputs = lambda size: Trainer._raw_inputs(fake, size)
    obs = jnp.array([[2.0, 0.0, 0.0, 1.0, 0.25]])  # an env of maze 2
    out = np.asarray(Trainer._normalize(fake, stats, obs))[0]
    np.testing.assert_allclose(out[:2], [0.0, 0.0], atol=1e-6)  # (2 - 2) / 1, (0 - 0) / 2: normalised either way
    if normalize_context:
        # maze 1's entry was always 1 and maze 2's always 0: both have the 1e-6 std floor
        np.testing.assert_allclose(out[2:4], [-1e6, 1e6], rtol=1e-5)
        np.testing.assert_allclose(out[4], 0.25 / 0.5, rtol=1e-5)
    else:
        np.testing.assert_array_equal(out[2:], [0.0, 1.0, 0.25])


def test_new_mazes_one_hot_under_the_running_statistics_by_hand():
    """2 mazes, 100 samples per iteration, 2 iterations per stage. Stage 2's first rollout sees maze 2's
    entry at 1 / 1e-6. After that iteration's 50 / 50 update it holds 50 of 300 samples: p = 1/6, so
    z = (1 - p) / sqrt(p (1 - p)) = sqrt(5). The zero-shot evaluation after stage 1 sees 1e6 too."""
    rows, zero_shot = schedule_rows(2, 100, 2, "seen")
    z = {(r["stage"], r["iteration"]): r["z_new_maze"] for r in rows}
    assert z[(1, 1)] == pytest.approx(1.0)  # fresh statistics: mean 0, std 1
    assert z[(2, 1)] == pytest.approx(1e6, rel=1e-5)
    assert z[(2, 2)] == pytest.approx(math.sqrt(5), rel=1e-5)
    assert zero_shot == [{"after_stage": 1, "maze": 2, "z": pytest.approx(1e6, rel=1e-5)}]


@pytest.mark.parametrize("normalize_position", [True, False])
def test_normalize_position_leaves_the_torso_xy_raw(normalize_position):
    """obs [proprio 1, x-y 2, context 2]; statistics of a run that walked along x only (y always 0)."""
    rows = jnp.array([[1.0, 0.0, 0.0, 1.0, 0.0], [3.0, 0.4, 0.0, 1.0, 0.0]])
    stats = running_statistics.update(running_statistics.init_state(jnp.zeros(5)), rows)
    env = SimpleNamespace(observation_parts=lambda: {"proprio": (0, 1), "position": (1, 3),
                                                                    "context": (3, 5)})
    fake = SimpleNamespace(config=TrainConfig(normalize_position=normalize_position, normalize_context=False),
                           env=env)
    fake._raw_inputs = lambda size: Trainer._raw_inputs(fake, size)
    obs = jnp.array([[2.0, 0.2, 0.8, 0.0, 1.0]])  # a corner maze's env, 0.8 up in y
    out = np.asarray(Trainer._normalize(fake, stats, obs))[0]
    assert out[0] == pytest.approx(0.0, abs=1e-6)  # (2 - 2) / 1
    np.testing.assert_array_equal(out[3:], [0.0, 1.0])  # the context raw in both
    if normalize_position:
        assert out[1] == pytest.approx(0.0, abs=1e-5)  # (0.2 - 0.2) / 0.2
        assert out[2] == pytest.approx(0.8 / 1e-6, rel=1e-5)  # y's std is the 1e-6 floor
    else:
        np.testing.assert_allclose(out[1:3], [0.2, 0.8])


def test_input_metrics_per_part_by_hand():
    env = SimpleNamespace(observation_parts=lambda: {"proprio": (0, 2), "context": (2, 3)})
    obs_n = jnp.array([[[1.0, -6.0, 0.0], [2.0, 3.0, 1e6]]])  # [L=1, B=2, O=3]
    m = Trainer._input_metrics(SimpleNamespace(env=env), obs_n)
    assert float(m["input/proprio_abs_max"]) == 6.0 and float(m["input/proprio_over_5"]) == 0.25
    assert float(m["input/context_abs_max"]) == 1e6 and float(m["input/context_over_5"]) == 0.5


@pytest.mark.parametrize("normalize_position", [True, False])
def test_memory_states_are_normalised_as_the_rollouts_are(normalize_position):
    """The memory stores raw states [S] and normalises them at replay (`_normalize_states`); the
    rollout's states are the normalised observation's first S entries. Both must agree."""
    rows = jnp.array([[1.0, 0.0, 0.0, 1.0, 0.0], [3.0, 0.4, 0.0, 1.0, 0.0]])
    stats = running_statistics.update(running_statistics.init_state(jnp.zeros(5)), rows)
    env = SimpleNamespace(observation_parts=lambda: {"proprio": (0, 1), "position": (1, 3),
                                                                    "context": (3, 5)})
    fake = SimpleNamespace(config=TrainConfig(normalize_position=normalize_position), env=env, state_size=3)
    fake._raw_inputs = lambda size: Trainer._raw_inputs(fake, size)
    obs = jnp.array([[2.0, 0.2, 0.8, 0.0, 1.0]])
    np.testing.assert_array_equal(np.asarray(Trainer._normalize_states(fake, stats, obs[:, :3])),
                                  np.asarray(Trainer._normalize(fake, stats, obs))[:, :3])
