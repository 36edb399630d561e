"""Tests for cdan_jax.agent.networks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from cdan_jax.agent.networks import (
    PolicyOutput,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    make_networks,
    sample_action,
)

# Same sizes as tests/test_losses.py: eager op compiles are cached per shape,
# so sharing shapes keeps the suite fast.
OBS, ACT, SP = 3, 2, 4
HID = (8, 8)


@pytest.fixture(scope="module")
def cdan_nets():
    nets = make_networks(OBS, ACT, state_pred_size=SP, hidden_sizes=HID)
    return nets, nets.init(jax.random.PRNGKey(0))


def test_shapes_and_leading_dims(cdan_nets):
    nets, params = cdan_nets
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 7, OBS))  # [T, B, obs]
    out = nets.policy_apply(params["policy"], obs)
    assert isinstance(out, PolicyOutput)
    assert out.mean.shape == (5, 7, ACT)
    assert out.log_std.shape == (5, 7, ACT)
    assert out.state_pred.shape == (5, 7, SP)
    v = nets.value_apply(params["value"], obs)
    assert v.shape == (5, 7)


def test_no_state_head_when_size_zero():
    nets = make_networks(OBS, ACT, hidden_sizes=HID)
    params = nets.init(jax.random.PRNGKey(0))
    out = nets.policy.apply(params["policy"], jnp.zeros((2, OBS)))
    assert out.state_pred is None
    assert "state_pred" not in params["policy"]["params"]
    # None must be an empty pytree node, so the output still jits/vmaps.
    out_j = jax.jit(nets.policy.apply)(params["policy"], jnp.zeros((2, OBS)))
    assert out_j.state_pred is None


def test_init_scheme_and_log_std():
    nets = make_networks(OBS, ACT, hidden_sizes=HID, init_log_std=-0.5)
    params = nets.init(jax.random.PRNGKey(3))
    p = params["policy"]["params"]
    np.testing.assert_allclose(p["log_std"], -0.5 * np.ones(ACT))
    # Orthogonal(0.01) on the mean head: columns have norm 0.01.
    k = np.asarray(p["mean"]["kernel"])
    np.testing.assert_allclose(np.linalg.norm(k, axis=0), 0.01, rtol=1e-4)
    np.testing.assert_array_equal(p["mean"]["bias"], 0.0)
    # Orthogonal(sqrt 2) on hidden layers (8x8 square: all singular values sqrt 2).
    h1 = np.asarray(p["trunk"]["hidden_1"]["kernel"])
    np.testing.assert_allclose(np.linalg.svd(h1)[1], np.sqrt(2.0), rtol=1e-4)
    vk = np.asarray(params["value"]["params"]["value"]["kernel"])
    np.testing.assert_allclose(np.linalg.norm(vk), 1.0, rtol=1e-4)
    # log_std is state-independent: same for every observation.
    out = nets.policy.apply(params["policy"], jax.random.normal(jax.random.PRNGKey(4), (3, OBS)))
    np.testing.assert_allclose(out.log_std, -0.5 * np.ones((3, ACT)))


def test_policy_and_value_are_separate(cdan_nets):
    nets, params = cdan_nets
    # Different keys -> different trunks (value_network='copy', not shared).
    a = params["policy"]["params"]["trunk"]["hidden_0"]["kernel"]
    b = params["value"]["params"]["trunk"]["hidden_0"]["kernel"]
    assert not np.allclose(a, b)


def test_state_pred_gradient_reaches_trunk_and_head(cdan_nets):
    nets, params = cdan_nets
    obs = jax.random.normal(jax.random.PRNGKey(5), (10, OBS))
    target = jax.random.normal(jax.random.PRNGKey(6), (10, SP))

    def loss(pp):
        return jnp.mean(jnp.square(nets.policy.apply(pp, obs).state_pred - target))

    g = jax.jit(jax.grad(loss))(params["policy"])["params"]
    for layer in ("hidden_0", "hidden_1"):
        assert float(jnp.abs(g["trunk"][layer]["kernel"]).max()) > 0.0
    assert float(jnp.abs(g["state_pred"]["kernel"]).max()) > 0.0
    assert float(jnp.abs(g["state_pred"]["bias"]).max()) > 0.0
    # It is a separate head: the action distribution's own heads get nothing.
    assert float(jnp.abs(g["mean"]["kernel"]).max()) == 0.0
    assert float(jnp.abs(g["log_std"]).max()) == 0.0


def test_activations():
    outs = {}
    for activation in ("tanh", "relu", "swish", "elu"):
        nets = make_networks(OBS, ACT, state_pred_size=SP, hidden_sizes=HID, activation=activation)
        params = nets.init(jax.random.PRNGKey(0))
        outs[activation] = np.asarray(
            nets.policy_apply(params["policy"], jnp.ones((2, OBS))).state_pred
        )
        assert np.all(np.isfinite(outs[activation]))
    # Same key, same weights: outputs differ only through the activation.
    assert not np.allclose(outs["tanh"], outs["relu"])


def test_bad_activation():
    with pytest.raises(ValueError):
        make_networks(OBS, ACT, activation="gelu6")


def test_networks_hashable_and_jittable_both_ways(cdan_nets):
    nets, params = cdan_nets
    assert hash(nets) == hash(make_networks(OBS, ACT, state_pred_size=SP, hidden_sizes=[8, 8]))
    obs = jnp.ones((2, OBS))
    f_static = jax.jit(lambda n, p, o: n.policy_apply(p, o).mean, static_argnums=0)
    f_pytree = jax.jit(lambda n, p, o: n.policy_apply(p, o).mean)
    np.testing.assert_allclose(f_static(nets, params["policy"], obs), f_pytree(nets, params["policy"], obs))
    assert jax.tree_util.tree_leaves(nets) == []


def test_gaussian_log_prob_and_entropy_vs_scipy():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(4, 5, ACT)).astype(np.float32)
    log_std = rng.normal(scale=0.5, size=(4, 5, ACT)).astype(np.float32)
    action = rng.normal(size=(4, 5, ACT)).astype(np.float32)
    ref_lp = stats.norm.logpdf(action, loc=mean, scale=np.exp(log_std)).sum(-1)
    ref_ent = stats.norm.entropy(scale=np.exp(log_std)).sum(-1)
    lp = gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(action))
    ent = gaussian_entropy(jnp.asarray(log_std))
    assert lp.shape == (4, 5) and ent.shape == (4, 5)
    np.testing.assert_allclose(lp, ref_lp, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ent, ref_ent, rtol=1e-5, atol=1e-5)
    # log_std of shape [A] broadcasts against [..., A].
    lp_b = gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std[0, 0]), jnp.asarray(action))
    ref_b = stats.norm.logpdf(action, loc=mean, scale=np.exp(log_std[0, 0])).sum(-1)
    np.testing.assert_allclose(lp_b, ref_b, rtol=1e-5, atol=1e-5)


def test_sample_action_statistics_and_unclipped():
    mean = jnp.full((20000, 2), jnp.array([0.9, -0.3]))
    log_std = jnp.full((20000, 2), jnp.log(jnp.array([0.5, 2.0])))
    a = sample_action(jax.random.PRNGKey(0), PolicyOutput(mean=mean, log_std=log_std))
    assert a.shape == (20000, 2)
    np.testing.assert_allclose(a.mean(0), [0.9, -0.3], atol=0.05)
    np.testing.assert_allclose(a.std(0), [0.5, 2.0], rtol=0.03)
    assert float(jnp.abs(a).max()) > 1.0  # not clipped to [-1, 1]
    # Deterministic given the key, and vmappable over keys.
    b = sample_action(jax.random.PRNGKey(0), PolicyOutput(mean=mean, log_std=log_std))
    np.testing.assert_array_equal(a, b)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    out = PolicyOutput(mean=jnp.zeros((3, 2)), log_std=jnp.zeros((3, 2)))
    v = jax.vmap(sample_action)(keys, out)
    assert v.shape == (3, 2)


def test_gaussian_kl_hand_value_and_zero_for_equal():
    p = PolicyOutput(mean=jnp.zeros((2, 1)), log_std=jnp.zeros((2, 1)))
    q = PolicyOutput(mean=jnp.ones((2, 1)), log_std=jnp.full((2, 1), 0.5))
    # 1-D: log(sq / sp) + (sp^2 + (mp - mq)^2) / (2 sq^2) - 1/2 = 0.5 + 2 / (2e) - 0.5 = 1/e
    np.testing.assert_allclose(gaussian_kl(p, q), [np.exp(-1.0)] * 2, rtol=1e-6)
    np.testing.assert_allclose(gaussian_kl(q, q), [0.0, 0.0], atol=1e-7)
