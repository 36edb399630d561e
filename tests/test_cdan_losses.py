"""Tests for cdan_jax.algo.cdan_losses against hand-derived values."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from cdan_jax.algo.cdan_losses import (
    diversity_loss,
    self_correction_loss,
    self_correction_mask,
    self_imitation_loss,
    state_prediction_loss,
)
from cdan_jax.agent.discriminator import TrajectoryDiscriminator


def test_state_prediction_loss_hand_values():
    pred = jnp.array([[[1.0, 2.0], [0.0, 0.0]], [[3.0, -1.0], [5.0, 5.0]]])  # [2, 2, 2]
    real = jnp.zeros((2, 2, 2))
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0]])
    # valid L1 sums: 3, 0, 4 -> mean 7/3 (the masked 10 is ignored)
    got = jax.jit(state_prediction_loss, static_argnums=3)(pred, real, mask, "sum")
    np.testing.assert_allclose(float(got), 7.0 / 3.0, rtol=1e-6)
    assert float(state_prediction_loss(pred, real, jnp.zeros((2, 2)), "sum")) == 0.0
    g = jax.grad(state_prediction_loss)(pred, real, mask, "sum")
    np.testing.assert_allclose(np.asarray(g[1, 1]), 0.0)
    np.testing.assert_allclose(np.asarray(g[0, 0]), np.array([1.0, 1.0]) / 3.0, rtol=1e-6)
    # the authors' mean over the S = 2 dims: half of the sum, and the default
    np.testing.assert_allclose(float(state_prediction_loss(pred, real, mask)), 7.0 / 6.0, rtol=1e-6)


def test_diversity_loss_hand_values():
    logits = jnp.array([[2.0, 0.0], [0.0, 1.0], [0.0, 10.0]])
    labels = jnp.array([0, 0, 0])
    ce0 = math.log(1 + math.exp(-2.0))  # correct, confident
    ce1 = math.log(1 + math.exp(1.0))  # wrong
    ce2 = math.log(1 + math.exp(10.0))  # very wrong: ~10, clipped to 5
    loss, m = jax.jit(diversity_loss)(logits, labels)
    np.testing.assert_allclose(float(loss), (ce0 + ce1 + 5.0) / 3, rtol=1e-6)
    np.testing.assert_allclose(float(m["disc_loss"]), float(loss))
    np.testing.assert_allclose(float(m["disc_accuracy"]), 1.0 / 3.0, rtol=1e-6)
    np.testing.assert_allclose(float(m["disc_clip_frac"]), 1.0 / 3.0, rtol=1e-6)
    assert ce2 > 5.0

    def ent(z):
        p = np.exp(z - np.logaddexp.reduce(z))
        return -np.sum(p * np.log(p))

    want_ent = np.mean([ent(np.asarray(r, np.float64)) for r in logits])
    np.testing.assert_allclose(float(m["disc_entropy"]), want_ent, rtol=1e-5)

    # mask drops the wrong examples
    loss_m, m_m = diversity_loss(logits, labels, jnp.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(float(loss_m), ce0, rtol=1e-6)
    np.testing.assert_allclose(float(m_m["disc_accuracy"]), 1.0)

    # clipped example has no gradient; others do
    g = jax.grad(lambda z: diversity_loss(z, labels)[0])(logits)
    np.testing.assert_allclose(np.asarray(g[2]), 0.0)
    assert np.all(np.abs(np.asarray(g[:2])) > 0)
    # d CE / d logit_label = p_label - 1, / N
    p0 = 1 / (1 + math.exp(-2.0))
    np.testing.assert_allclose(float(g[0, 0]), (p0 - 1) / 3, rtol=1e-5)

    # empty mask: 0, finite
    loss_e, m_e = diversity_loss(logits, labels, jnp.zeros(3))
    assert float(loss_e) == 0.0 and all(np.isfinite(float(v)) for v in m_e.values())


def test_diversity_gradient_flows_to_states():
    """The policy gets its diversity gradient through the predicted states fed to D_phi."""
    model = TrajectoryDiscriminator(num_classes=3, hidden_size=16)
    states = jnp.asarray(np.random.default_rng(0).standard_normal((4, 8, 5)), jnp.float32)
    mask = jnp.ones((4, 8)).at[0, 4:].set(0.0)
    labels = jnp.array([0, 1, 2, 0])
    params = jax.jit(model.init)(jax.random.PRNGKey(1), states)

    def loss_fn(s):
        return diversity_loss(model.apply(params, s, mask), labels)[0]

    g = jax.jit(jax.grad(loss_fn))(states)
    assert g.shape == states.shape
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.abs(g).sum()) > 0
    # every window's valid steps receive gradient; masked-out steps receive none (causality)
    assert np.all(np.abs(np.asarray(g[:, :4])).sum(axis=(1, 2)) > 0)
    np.testing.assert_allclose(np.asarray(g[0, 4:]), 0.0)


def test_self_correction_mask():
    stored = jnp.array([1.0, 2.0, 3.0, 4.0])
    new = jnp.array([0.5, 2.0, 5.0, 1.0])
    valid = jnp.array([True, True, True, False])
    got = jax.jit(self_correction_mask)(stored, new, valid)
    np.testing.assert_array_equal(np.asarray(got), [True, False, False, False])


def test_self_correction_loss_hand_values():
    stored = jnp.array([[math.log(3.0), 0.0], [0.0, 0.0], [5.0, -5.0]])  # p = [.75,.25], [.5,.5]
    new = jnp.array([[0.0, 0.0], [0.0, math.log(3.0)], [1.0, 2.0]])  # q = [.5,.5], [.25,.75]
    better = jnp.array([True, True, False])
    soft_ce, m = jax.jit(self_correction_loss)(stored, new, better)
    ce0 = -(0.75 * math.log(0.5) + 0.25 * math.log(0.5))  # = log 2
    ce1 = -(0.5 * math.log(0.25) + 0.5 * math.log(0.75))
    np.testing.assert_allclose(float(soft_ce), (ce0 + ce1) / 2, rtol=1e-6)
    np.testing.assert_allclose(float(m["sc_loss"]), float(soft_ce))
    np.testing.assert_allclose(float(m["sc_rate"]), 2.0 / 3.0, rtol=1e-6)
    # argmax: stored [0, 0 (tie -> first), 0], new [0 (tie), 1, 1] -> agree on row 0 only
    np.testing.assert_allclose(float(m["sc_agreement"]), 1.0 / 3.0, rtol=1e-6)

    # valid restricts rate/agreement and the loss
    soft_v, m_v = self_correction_loss(stored, new, better, jnp.array([True, False, True]))
    np.testing.assert_allclose(float(soft_v), ce0, rtol=1e-6)
    np.testing.assert_allclose(float(m_v["sc_rate"]), 0.5, rtol=1e-6)


def test_self_correction_loss_empty_mask_is_zero():
    rng = np.random.default_rng(0)
    stored = jnp.asarray(rng.standard_normal((5, 3)), jnp.float32)
    new = jnp.asarray(rng.standard_normal((5, 3)), jnp.float32)
    soft_ce, m = self_correction_loss(stored, new, jnp.zeros(5, bool))
    assert float(soft_ce) == 0.0
    assert float(m["sc_rate"]) == 0.0
    g = jax.grad(lambda z: self_correction_loss(stored, z, jnp.zeros(5, bool))[0])(new)
    np.testing.assert_array_equal(np.asarray(g), 0.0)


def test_self_correction_sign_convention():
    """Policy descends +soft_ce -> q moves toward p; discriminator descends -soft_ce -> away."""
    stored = jnp.array([[2.0, 0.0, -1.0], [0.0, 3.0, 0.0]])
    new = jnp.array([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0]])
    better = jnp.array([True, True])
    p = jax.nn.softmax(stored)

    def kl(z):
        q = jax.nn.softmax(z)
        return jnp.sum(p * (jnp.log(p) - jnp.log(q)), axis=-1)

    g = jax.grad(lambda z: self_correction_loss(stored, z, better)[0])(new)
    # d soft_ce / d new = (q - p) / n_masked
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.nn.softmax(new) - p) / 2, rtol=1e-5)
    lr = 0.5
    toward = new - lr * g  # policy side
    away = new + lr * g  # discriminator side (descent on -soft_ce)
    assert np.all(np.asarray(kl(toward)) < np.asarray(kl(new)))
    assert np.all(np.asarray(kl(away)) > np.asarray(kl(new)))
    # no gradient into the soft labels
    g_stored = jax.grad(lambda z: self_correction_loss(z, new, better)[0])(stored)
    np.testing.assert_array_equal(np.asarray(g_stored), 0.0)


def test_self_imitation_loss_hand_values():
    log_probs = jnp.array([[-1.0, -2.0], [-3.0, -4.0], [-5.0, -6.0]])  # [N=3, L=2]
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    # windows 0 and 1 imitated: steps -1, -2, -3 (window 1's masked -4 ignored) -> nll 2
    nll, m = self_imitation_loss(log_probs, mask, jnp.array([True, True, False]))
    assert float(nll) == 2.0 and float(m["imitation_nll"]) == 2.0 and float(m["imitation_windows"]) == 2.0
    nll, _ = self_imitation_loss(log_probs, mask, jnp.array([False, False, True]))
    assert float(nll) == 5.5
    nll, m = self_imitation_loss(log_probs, mask, jnp.array([False, False, False]))
    assert float(nll) == 0.0 and float(m["imitation_windows"]) == 0.0
    # its gradient is -w / sum(w) on each imitated step's log-prob
    g = jax.grad(lambda lp: self_imitation_loss(lp, mask, jnp.array([True, True, False]))[0])(log_probs)
    np.testing.assert_allclose(g, [[-1 / 3, -1 / 3], [-1 / 3, 0.0], [0.0, 0.0]], rtol=1e-6)
