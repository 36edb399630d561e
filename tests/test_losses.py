"""Tests for cdan_jax.algo.ppo_losses (GAE and PPO loss), checked against hand-derived numbers."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from cdan_jax.agent.networks import make_networks
from cdan_jax.algo.ppo_losses import PPOBatch, compute_gae, ppo_loss

G, L = 0.99, 0.95


# --------------------------------------------------------------------------- GAE


def _gae_reference(r, v, nv, term, done, g, lam):
    """Plain Python double loop, written straight from the definition."""
    T, B = r.shape
    adv = np.zeros((T, B), np.float64)
    for b in range(B):
        next_adv = 0.0
        for t in reversed(range(T)):
            delta = r[t, b] + g * (1.0 - term[t, b]) * nv[t, b] - v[t, b]
            next_adv = delta + g * lam * (1.0 - done[t, b]) * next_adv
            adv[t, b] = next_adv
    return adv, adv + v


def test_gae_matches_python_loop_random():
    rng = np.random.default_rng(0)
    T, B = 7, 5
    r = rng.normal(size=(T, B)).astype(np.float32)
    v = rng.normal(size=(T, B)).astype(np.float32)
    nv = rng.normal(size=(T, B)).astype(np.float32)
    term = (rng.random((T, B)) < 0.2).astype(np.float32)
    trunc = (rng.random((T, B)) < 0.2).astype(np.float32) * (1 - term)
    done = np.maximum(term, trunc)
    assert term.sum() > 0 and trunc.sum() > 0  # both kinds of episode end present
    ref_adv, ref_ret = _gae_reference(r, v, nv, term, done, G, L)
    adv, ret = jax.jit(compute_gae)(r, v, nv, term, done, G, L)
    assert adv.shape == (T, B) and ret.shape == (T, B)
    assert adv.dtype == jnp.float32
    np.testing.assert_allclose(adv, ref_adv, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, atol=1e-5)


def _col(x):
    return jnp.asarray(x, jnp.float32)[:, None]  # [T] -> [T, 1]


def test_gae_hand_no_done():
    z = [0.0, 0.0, 0.0]
    adv, ret = compute_gae(_col([1, 1, 1]), _col(z), _col(z), _col(z), _col(z), G, L)
    gl = G * L
    np.testing.assert_allclose(adv[:, 0], [1 + gl + gl**2, 1 + gl, 1], atol=1e-6)
    np.testing.assert_allclose(ret, adv)  # values are zero


def test_gae_hand_termination_cuts_and_no_bootstrap():
    # Termination at t=1: next_values[1] = 10 must be ignored (no bootstrap),
    # and A_1 must not see A_2.
    nv = _col([0.0, 10.0, 0.0])
    term = done = _col([0, 1, 0])
    adv, _ = compute_gae(_col([1, 1, 1]), _col([0, 0, 0]), nv, term, done, G, L)
    np.testing.assert_allclose(adv[:, 0], [1 + G * L * 1.0, 1.0, 1.0], atol=1e-6)


def test_gae_hand_truncation_bootstraps_but_cuts():
    # Truncation at t=1 (done, not terminated): delta_1 = 1 + gamma * 10,
    # and the recursion still stops there (A_1 does not see A_2).
    nv = _col([0.0, 10.0, 0.0])
    term = _col([0, 0, 0])
    done = _col([0, 1, 0])
    adv, _ = compute_gae(_col([1, 1, 1]), _col([0, 0, 0]), nv, term, done, G, L)
    a1 = 1 + G * 10.0
    np.testing.assert_allclose(adv[:, 0], [1 + G * L * a1, a1, 1.0], atol=1e-5)


def test_gae_nonzero_values_and_traced_gamma():
    # T=2, B=1 with values; gamma/lambda passed as traced scalars.
    r, v, nv = _col([1.0, 2.0]), _col([0.5, -1.0]), _col([-1.0, 3.0])
    z = _col([0, 0])
    f = jax.jit(compute_gae)
    adv, ret = f(r, v, nv, z, z, jnp.float32(0.9), jnp.float32(0.5))
    d1 = 2.0 + 0.9 * 3.0 - (-1.0)
    d0 = 1.0 + 0.9 * (-1.0) - 0.5
    np.testing.assert_allclose(adv[:, 0], [d0 + 0.9 * 0.5 * d1, d1], atol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [d0 + 0.45 * d1 + 0.5, d1 - 1.0], atol=1e-6)


# --------------------------------------------------------------------------- PPO

OBS, ACT = 3, 2
MU = np.array([0.3, -0.2], np.float32)
LOG_STD = np.array([-0.5, 0.25], np.float32)
V_CONST = 0.7


@pytest.fixture(scope="module")
def hand_setup():
    """Networks whose outputs are known in closed form.

    All weights are zeroed, so the policy mean is the mean-head bias (MU) and
    the value is the value-head bias (V_CONST) for every observation; log_std
    is LOG_STD. Every quantity of the loss can then be computed by hand.
    """
    nets = make_networks(OBS, ACT, hidden_sizes=(8, 8))
    params = nets.init(jax.random.PRNGKey(0))
    pp = jax.tree_util.tree_map(jnp.zeros_like, params["policy"])
    pp["params"]["mean"]["bias"] = jnp.asarray(MU)
    pp["params"]["log_std"] = jnp.asarray(LOG_STD)
    vp = jax.tree_util.tree_map(jnp.zeros_like, params["value"])
    vp["params"]["value"]["bias"] = jnp.asarray([V_CONST], jnp.float32)
    return nets, pp, vp


RATIOS = np.array([1.3, 0.7, 1.1, 0.7, 1.3, 0.9])
ADVS = np.array([2.0, 1.0, -1.0, -1.0, -1.0, -3.0])
RET_MINUS_V = np.array([1.0, -2.0, 0.5, 0.0, 3.0, -1.0])  # returns - V
OLD_V_MINUS_V = np.array([0.5, -0.1, 0.0, 1.0, -1.0, 0.05])  # old values - V


def _batch(ratios=RATIOS, advs=ADVS):
    n = len(ratios)
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    actions = rng.normal(size=(n, ACT)).astype(np.float32)
    # New log-prob by hand (scipy), then old = new - log(ratio).
    new_lp = stats.norm.logpdf(actions, loc=MU, scale=np.exp(LOG_STD)).sum(-1)
    return PPOBatch(
        obs=jnp.asarray(obs),
        actions=jnp.asarray(actions),
        log_probs=jnp.asarray(new_lp - np.log(ratios), jnp.float32),
        values=jnp.asarray(V_CONST + OLD_V_MINUS_V[:n], jnp.float32),
        advantages=jnp.asarray(advs, jnp.float32),
        returns=jnp.asarray(V_CONST + RET_MINUS_V[:n], jnp.float32),
    )


ENTROPY = float(np.sum(LOG_STD + 0.5 * (1 + math.log(2 * math.pi))))


def test_ppo_loss_hand_values(hand_setup):
    nets, pp, vp = hand_setup
    loss, m = ppo_loss(
        pp, vp, nets, _batch(), clip_eps=0.2, value_coef=0.5, entropy_coef=0.01,
        normalize_advantages=False,
    )
    # Per-sample min(r*A, clip(r)*A), clip 0.2:
    #   r=1.3,A= 2 -> min(2.6, 2.4)   = 2.4  (clipped: no gain past 1.2)
    #   r=0.7,A= 1 -> min(0.7, 0.8)   = 0.7  (unclipped: pessimistic side)
    #   r=1.1,A=-1 -> -1.1                     (inside range)
    #   r=0.7,A=-1 -> min(-0.7, -0.8) = -0.8 (clipped)
    #   r=1.3,A=-1 -> min(-1.3, -1.2) = -1.3 (unclipped: pessimistic side)
    #   r=0.9,A=-3 -> -2.7                     (inside range)
    expected_policy = -(2.4 + 0.7 - 1.1 - 0.8 - 1.3 - 2.7) / 6  # = 0.46667
    expected_value = 0.5 * (1 + 4 + 0.25 + 0 + 9 + 1) / 6
    np.testing.assert_allclose(m["policy_loss"], expected_policy, rtol=1e-5)
    np.testing.assert_allclose(m["value_loss"], expected_value, rtol=1e-5)
    np.testing.assert_allclose(m["entropy"], ENTROPY, rtol=1e-5)
    np.testing.assert_allclose(m["clip_fraction"], 4 / 6, rtol=1e-6)
    expected_kl = np.mean((RATIOS - 1) - np.log(RATIOS))
    np.testing.assert_allclose(m["approx_kl"], expected_kl, rtol=1e-4)
    # total = policy + c_v * value - c_e * entropy, exactly.
    assert float(m["total_loss"]) == float(loss)
    assert float(loss) == float(
        m["policy_loss"] + 0.5 * m["value_loss"] - 0.01 * m["entropy"]
    )
    np.testing.assert_allclose(
        loss, expected_policy + 0.5 * expected_value - 0.01 * ENTROPY, rtol=1e-5
    )
    assert set(m) == {
        "total_loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction",
    }
    assert all(jnp.shape(x) == () for x in m.values())


def test_ppo_loss_clipped_value(hand_setup):
    nets, pp, vp = hand_setup
    _, m = ppo_loss(
        pp, vp, nets, _batch(), clip_eps=0.2, value_coef=0.5, entropy_coef=0.0,
        normalize_advantages=False, clip_value=True,
    )
    # V - old = -OLD_V_MINUS_V = [-0.5, 0.1, 0, -1, 1, -0.05], clipped to +-0.2
    # -> V_clip - V_const = old - V + clip(...) = [0.3, 0, 0, 0.8, -0.8, 0].
    # Errors vs returns (returns - V_const = RET_MINUS_V):
    #   unclipped: [-1, 2, -0.5, 0, -3, 1]; clipped: [-0.7, 2, -0.5, 0.8, -3.8, 1]
    #   max of squares: [1, 4, 0.25, 0.64, 14.44, 1]
    expected = 0.5 * (1 + 4 + 0.25 + 0.64 + 14.44 + 1) / 6
    np.testing.assert_allclose(m["value_loss"], expected, rtol=1e-5)


def test_ppo_loss_normalized_advantages(hand_setup):
    nets, pp, vp = hand_setup
    _, m = ppo_loss(
        pp, vp, nets, _batch(), clip_eps=0.2, value_coef=0.5, entropy_coef=0.01,
    )
    a = (ADVS - ADVS.mean()) / (ADVS.std() + 1e-8)
    r = RATIOS
    expected = -np.mean(np.minimum(r * a, np.clip(r, 0.8, 1.2) * a))
    np.testing.assert_allclose(m["policy_loss"], expected, rtol=1e-5)


def test_ppo_loss_old_equals_new(hand_setup):
    nets, pp, vp = hand_setup
    b = _batch(ratios=np.ones(6))
    _, m = ppo_loss(
        pp, vp, nets, b, clip_eps=0.2, value_coef=0.5, entropy_coef=0.01,
        normalize_advantages=False,
    )
    np.testing.assert_allclose(m["approx_kl"], 0.0, atol=1e-6)
    assert float(m["clip_fraction"]) == 0.0
    np.testing.assert_allclose(m["policy_loss"], -ADVS.mean(), rtol=1e-5)


def test_ppo_clipped_sample_has_no_policy_gradient(hand_setup):
    nets, pp, vp = hand_setup

    def policy_only(p, b):
        return ppo_loss(
            p, vp, nets, b, clip_eps=0.2, value_coef=0.0, entropy_coef=0.0,
            normalize_advantages=False,
        )[0]

    grad_fn = jax.jit(jax.grad(policy_only))
    # r=1.3, A>0: on the flat (clipped) branch -> zero gradient.
    g = grad_fn(pp, _batch(np.array([1.3]), np.array([2.0])))
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(g))
    # r=1.1, A>0: inside the range -> gradient flows into the mean head.
    g = grad_fn(pp, _batch(np.array([1.1]), np.array([2.0])))
    assert float(jnp.abs(g["params"]["mean"]["bias"]).max()) > 0.0


def test_ppo_gradients_reach_both_networks():
    nets = make_networks(OBS, ACT, hidden_sizes=(8, 8))
    params = nets.init(jax.random.PRNGKey(0))
    b = _batch()

    def f(pp, vp):
        return ppo_loss(pp, vp, nets, b, clip_eps=0.2, value_coef=0.5, entropy_coef=0.01)[0]

    gp, gv = jax.jit(jax.grad(f, argnums=(0, 1)))(params["policy"], params["value"])
    assert float(jnp.abs(gp["params"]["trunk"]["hidden_0"]["kernel"]).max()) > 0
    assert float(jnp.abs(gp["params"]["log_std"]).max()) > 0
    assert float(jnp.abs(gv["params"]["trunk"]["hidden_0"]["kernel"]).max()) > 0


def test_ppo_jit_traced_coefficients_compile_once(hand_setup):
    nets, pp, vp = hand_setup
    b = _batch()
    traces = []

    def counted(*args, **kwargs):
        traces.append(1)  # Python side effect: runs only while tracing
        return ppo_loss(*args, **kwargs)

    static = ("networks", "normalize_advantages", "clip_value")
    f = jax.jit(counted, static_argnames=static)
    kw = dict(normalize_advantages=False, clip_value=False)
    out1 = f(pp, vp, networks=nets, batch=b, clip_eps=jnp.float32(0.2),
             value_coef=jnp.float32(0.5), entropy_coef=jnp.float32(0.01), **kw)
    out2 = f(pp, vp, networks=nets, batch=b, clip_eps=jnp.float32(0.35),
             value_coef=jnp.float32(1.0), entropy_coef=jnp.float32(0.0), **kw)
    assert len(traces) == 1
    if hasattr(f, "_cache_size"):
        assert f._cache_size() == 1
    # The traced values really were used.
    ref1 = ppo_loss(pp, vp, nets, b, clip_eps=0.2, value_coef=0.5, entropy_coef=0.01, **kw)
    ref2 = ppo_loss(pp, vp, nets, b, clip_eps=0.35, value_coef=1.0, entropy_coef=0.0, **kw)
    for out, ref in ((out1, ref1), (out2, ref2)):
        for k in ref[1]:
            np.testing.assert_allclose(out[1][k], ref[1][k], rtol=1e-5, atol=1e-7)
    # clip 0.35: only |r-1| = 0.3 samples are now inside -> clip_fraction 0.
    assert float(out2[1]["clip_fraction"]) == 0.0

    # The real function also jits directly with the same static set.
    g = jax.jit(ppo_loss, static_argnames=static)
    g(pp, vp, nets, b, clip_eps=jnp.float32(0.2), value_coef=jnp.float32(0.5),
      entropy_coef=jnp.float32(0.01), **kw)
    g(pp, vp, nets, b, clip_eps=jnp.float32(0.3), value_coef=jnp.float32(0.4),
      entropy_coef=jnp.float32(0.02), **kw)
    if hasattr(g, "_cache_size"):
        assert g._cache_size() == 1
