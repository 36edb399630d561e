"""benchmarks/probes/sc_parts_cpu.py's two hand-checkable pieces: the expected share of the zero-gradient
Adam steps (against optax's Adam itself) and the critic's split into what V reads and the state head."""

import numpy as np
import optax
import pytest

from benchmarks.probes.sc_parts_cpu import HEAD, adam_momentum_share, flat


class _Cfg:
    de_updates, update_epochs, num_minibatches = 4, 4, 32


def test_momentum_share_matches_optax_adam_after_steps_that_point_one_way():
    """128 steps of one constant gradient, then 4 of a zero one (the aux steps of `sc` at sc weight 0,
    on PPO's Adam): the zero steps' path over the 128 steps' equals sum_k b1^k / sqrt(b2^k) / 128
    within bias correction's effect (a fraction of a percent after 128 steps)."""
    opt = optax.adam(1e-3)
    p = np.zeros(3, np.float32)
    g = np.array([1.0, -2.0, 0.5], np.float32)
    state = opt.init(p)

    def steps(p, state, grad, n):
        start = p.copy()
        for _ in range(n):
            upd, state = opt.update(grad, state, p)
            p = np.asarray(optax.apply_updates(p, upd))
        return p, state, np.linalg.norm(p - start)

    p, state, ppo = steps(p, state, g, 128)
    p, state, aux = steps(p, state, np.zeros_like(g), 4)
    want = sum(0.9 ** k / np.sqrt(0.999 ** k) for k in range(1, 5)) / 128
    assert adam_momentum_share(_Cfg) == pytest.approx(want)
    assert want * 128 == pytest.approx(3.1, abs=0.05)
    assert aux / ppo == pytest.approx(want, rel=0.01)


def test_flat_splits_the_critic_into_what_v_reads_and_the_state_head():
    tree = {"params": {"trunk": {"hidden_0": {"kernel": np.arange(4.0).reshape(1, 2, 2)}},
                       "value": {"bias": np.array([[5.0]])},
                       HEAD: {"bias": np.array([[7.0, 8.0]])}}}  # [seeds=1, ...]: seed 0's leaves
    assert sorted(flat(tree)) == [0, 1, 2, 3, 5, 7, 8]
    assert sorted(flat(tree, head=False)) == [0, 1, 2, 3, 5]
    assert sorted(flat(tree, head=True)) == [7, 8]
