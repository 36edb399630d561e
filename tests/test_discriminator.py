"""Tests for cdan_jax.agent.discriminator.TrajectoryDiscriminator."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cdan_jax.agent.discriminator import TrajectoryDiscriminator
from cdan_jax.algo.cdan_losses import diversity_loss

N, L, S, K = 6, 10, 4, 3

MODEL = TrajectoryDiscriminator(num_classes=K, hidden_size=16)
# Jitted once at module level: eager flax RNN calls (and fresh jit wrappers) recompile and are
# slow on CPU; inputs are host numpy so the tests compile no PRNG kernels of their own.
apply = jax.jit(MODEL.apply, static_argnames="method")
_jit_init = {}


def _init(model, key=0):
    """Params for ``model`` (one jitted init per model; params do not depend on N or L)."""
    if id(model) not in _jit_init:
        _jit_init[id(model)] = jax.jit(model.init)
    return _jit_init[id(model)](jax.random.PRNGKey(key), jnp.zeros((N, L, S)))


def _states(seed):
    return np.random.default_rng(seed).standard_normal((N, L, S)).astype(np.float32)


def test_output_shape_and_finite():
    params = _init(MODEL)
    x = _states(1)
    logits = apply(params, x)
    assert logits.shape == (N, K)
    assert np.all(np.isfinite(np.asarray(logits)))
    # an all-ones mask equals no mask
    logits_m = apply(params, x, np.ones((N, L), np.float32))
    np.testing.assert_allclose(np.asarray(logits_m), np.asarray(logits), rtol=1e-5, atol=1e-6)


def test_masked_pooling_equals_first_half_run():
    params = _init(MODEL)
    x = _states(2)
    half = L // 2
    mask = np.concatenate([np.ones((N, half)), np.zeros((N, L - half))], axis=1).astype(np.float32)
    # Garbage after the mask must not matter: the LSTM is causal and pooling ignores it.
    x_garbage = x.copy()
    x_garbage[:, half:] = 1e3
    masked = apply(params, x_garbage, mask)
    first_half = apply(params, x[:, :half])
    np.testing.assert_allclose(np.asarray(masked), np.asarray(first_half), rtol=1e-5, atol=1e-5)
    # And equals manual pooling of the per-step logits.
    steps = np.asarray(apply(params, x, method="per_step_logits"))
    assert steps.shape == (N, L, K)
    np.testing.assert_allclose(
        np.asarray(apply(params, x, mask)), steps[:, :half].mean(axis=1), rtol=1e-5, atol=1e-6
    )
    # Ragged masks (bool works too): each row its own length.
    lengths = np.array([1, 2, 3, 5, 7, 10])
    ragged = np.arange(L)[None] < lengths[:, None]
    want = np.stack([steps[i, :n].mean(0) for i, n in enumerate(lengths)])
    np.testing.assert_allclose(np.asarray(apply(params, x, ragged)), want, rtol=1e-5, atol=1e-6)


def test_all_zero_mask_is_finite():
    params = _init(MODEL)
    x = _states(3)
    zeros = np.zeros((N, L), np.float32)
    logits = apply(params, x, zeros)
    np.testing.assert_array_equal(np.asarray(logits), 0.0)
    # gradients are finite too
    g = jax.jit(jax.grad(lambda p: MODEL.apply(p, x, zeros).sum()))(params)
    for leaf in jax.tree_util.tree_leaves(g):
        assert np.all(np.isfinite(np.asarray(leaf)))


def _synthetic(rng, n, length=20, s=S):
    """Class 0 drifts +x, class 1 drifts -x; random start, noisy steps. Host numpy (no compile).

    Returns:
        states ``[n, length, s]`` float32, labels ``[n]`` int32.
    """
    labels = rng.integers(0, 2, size=n).astype(np.int32)
    direction = np.where(labels == 0, 1.0, -1.0)
    steps = 0.1 * rng.standard_normal((n, length, s))
    steps[:, :, 0] += 0.1 * direction[:, None]
    start = 0.5 * rng.standard_normal((n, 1, s))
    return (start + np.cumsum(steps, axis=1)).astype(np.float32), labels


def test_learns_to_separate_two_classes():
    model = TrajectoryDiscriminator(num_classes=2, hidden_size=16)
    params = _init(model, key=1)
    rng = np.random.default_rng(0)
    n_steps, batch = 200, 64
    xs, ys = _synthetic(rng, n_steps * batch)
    xs = xs.reshape(n_steps, batch, *xs.shape[1:])  # [200, 64, 20, S]
    ys = ys.reshape(n_steps, batch)
    opt = optax.adam(1e-2)

    def train(params, xs, ys):
        def step(carry, xy):
            params, opt_state = carry
            x, y = xy
            (loss, _), g = jax.value_and_grad(
                lambda p: diversity_loss(model.apply(p, x), y), has_aux=True
            )(params)
            updates, opt_state = opt.update(g, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), (xs, ys))
        return params, losses

    params, losses = jax.jit(train)(params, xs, ys)
    x, y = _synthetic(np.random.default_rng(123), 512)  # fresh samples
    _, metrics = jax.jit(lambda p: diversity_loss(model.apply(p, x), y))(params)
    assert float(metrics["disc_accuracy"]) > 0.95, metrics
    assert float(losses[-20:].mean()) < 0.5 * float(losses[:20].mean())


def test_param_tree_layout_and_no_dead_submodule_names():
    """The params are the LSTM cell's at top level ("OptimizedLSTMCell_0", as checkpoints hold them)
    and the head; every name the module gives a submodule is a key of that tree (an auto name,
    ``<Class>_<n>``, aside): the RNN wrapper was named "lstm" but holds no params, so that name was
    in no checkpoint."""
    params = _init(MODEL)["params"]
    shapes = jax.tree_util.tree_map(lambda a: tuple(a.shape), params)
    h = 16
    cell = {**{g: {"kernel": (S, h)} for g in ("ii", "if", "ig", "io")},  # input -> gate, no bias
            **{g: {"kernel": (h, h), "bias": (h,)} for g in ("hi", "hf", "hg", "ho")}}  # hidden -> gate
    assert shapes == {"OptimizedLSTMCell_0": cell, "head": {"kernel": (h, K), "bias": (K,)}}
    _, state = MODEL.apply({"params": params}, _states(5), capture_intermediates=True, mutable=["intermediates"])
    named = {k for k in state["intermediates"] if k != "__call__" and not re.fullmatch(r"[A-Za-z]+_\d+", k)}
    assert named == {"head"} and named <= set(params), named
