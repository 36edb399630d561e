"""CDAN loss terms: diversity exploration (eqs. 3-4) and adversarial self-correction (eq. 5).

All functions are pure, shape-static and jit/vmap friendly. Losses are written as quantities to
MINIMISE; the sign conventions relative to the paper's max/min formulations are spelled out in
each docstring.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over entries where ``mask`` is 1; 0 when the mask is empty."""
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def state_prediction_loss(
    pred_states: jax.Array, real_states: jax.Array, mask: jax.Array
) -> jax.Array:
    """Equation 4: L1 between predicted and real next states.

    The absolute error is summed over the state dimension and averaged over the valid
    (``mask == 1``) entries, so padding after an episode end does not dilute the loss.

    Args:
        pred_states: ``[..., S]`` predicted ``s_hat_t``.
        real_states: ``[..., S]`` observed ``s_t``.
        mask: ``[...]`` 0/1.

    Returns:
        scalar loss (0 when the mask is empty).
    """
    l1 = jnp.sum(jnp.abs(pred_states - real_states), axis=-1)  # [...]
    return _masked_mean(l1, mask)


def diversity_loss(
    logits: jax.Array,
    labels: jax.Array,
    mask: jax.Array | None = None,
    clip: float = 5.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Equation 3 (``max_{theta,phi} E log D_phi(tau_hat | c)``) as a loss to MINIMISE.

    Both the policy (through the predicted states fed to D_phi) and the discriminator minimise
    the same mean cross entropy ``-log softmax(logits)[label]``. Each example's CE is clipped
    to ``<= clip`` (the authors clip the discriminator loss to [-5, 5]; CE is >= 0 so only the
    upper bound matters). A clipped example contributes no gradient, which keeps a few
    hopeless windows from dominating the update.

    Args:
        logits: ``[N, K]`` discriminator logits.
        labels: ``[N]`` int class (context / maze index).
        mask: ``[N]`` 0/1 valid windows, or None for all.
        clip: per-example CE upper bound.

    Returns:
        ``(loss, metrics)``: loss scalar; metrics ``disc_loss`` (the clipped loss),
        ``disc_accuracy`` (masked mean of ``argmax == label``), ``disc_entropy`` (masked mean
        entropy of the predicted distribution), ``disc_clip_frac`` (fraction of valid examples
        whose CE hit the clip).
    """
    if mask is None:
        mask = jnp.ones(labels.shape, logits.dtype)
    logp = jax.nn.log_softmax(logits, axis=-1)  # [N, K]
    ce = -jnp.take_along_axis(logp, labels[:, None].astype(jnp.int32), axis=-1)[:, 0]  # [N]
    ce_clipped = jnp.minimum(ce, clip)
    loss = _masked_mean(ce_clipped, mask)
    correct = (jnp.argmax(logits, axis=-1) == labels).astype(logits.dtype)
    entropy = -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    metrics = {
        "disc_loss": loss,
        "disc_accuracy": _masked_mean(correct, mask),
        "disc_entropy": _masked_mean(entropy, mask),
        "disc_clip_frac": _masked_mean((ce >= clip).astype(logits.dtype), mask),
    }
    return loss, metrics


def self_correction_mask(
    stored_returns: jax.Array, new_returns: jax.Array, valid: jax.Array
) -> jax.Array:
    """Windows where the stored trajectory beats the new rollout from the same start state.

    Args:
        stored_returns: ``[N]`` discounted return of the memory window ``tau'``.
        new_returns: ``[N]`` discounted return of the current policy's rollout.
        valid: ``[N]`` bool (e.g. the sampled slot was filled).

    Returns:
        ``[N]`` bool, ``stored > new and valid`` (the condition of eq. 5). Where it is False
        the trainer replaces the memory entry with the new rollout.
    """
    return (stored_returns > new_returns) & valid.astype(bool)


def self_correction_loss(
    stored_logits: jax.Array,
    new_logits: jax.Array,
    better_mask: jax.Array,
    valid: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Equation 5: ``min_phi max_theta E[ D(tau') log D(tau_hat) ]`` where ``R(tau') > R(tau_hat)``.

    ``p = softmax(stored_logits)`` (D on the memory window tau') is a soft label under
    ``stop_gradient``; ``q = softmax(new_logits)`` is D on the current policy's predicted
    window tau_hat from the same start state. Returns

        soft_ce = masked mean over (better_mask & valid) of  -sum_k p_k log q_k   (0 if empty)

    Sign convention (the trainer applies the two signs with two SEPARATE gradient
    computations, e.g. ``grad_theta(+soft_ce)`` and ``grad_phi(-soft_ce)``):

    * POLICY theta maximises ``E[p log q]`` = minimises ``+soft_ce``: the new trajectory is
      pulled toward the old, better skill (authors' weight 0.0033).
    * DISCRIMINATOR phi minimises the positive expression ``E[p log q]`` = minimises
      ``-soft_ce``: it learns to tell tau_hat apart from tau'. That direction is unbounded
      (CE can grow without limit), so the trainer should keep its weight small and/or clip the
      gradient norm (authors: 1.5).

    Because ``p`` is stop-gradiented, the discriminator's gradient flows only through
    ``new_logits``; compute ``stored_logits`` with the same phi for consistency.

    Args:
        stored_logits: ``[N, K]`` D_phi(tau').
        new_logits: ``[N, K]`` D_phi(tau_hat).
        better_mask: ``[N]`` bool, from :func:`self_correction_mask`.
        valid: ``[N]`` bool, windows that exist at all (default all valid).

    Returns:
        ``(soft_ce, metrics)``; metrics ``sc_loss`` (= soft_ce), ``sc_rate`` (fraction of
        valid windows where the stored one was better), ``sc_agreement`` (fraction of valid
        windows where ``argmax stored == argmax new``).
    """
    if valid is None:
        valid = jnp.ones(better_mask.shape, bool)
    better = better_mask.astype(bool) & valid.astype(bool)
    p = jax.lax.stop_gradient(jax.nn.softmax(stored_logits, axis=-1))  # [N, K]
    logq = jax.nn.log_softmax(new_logits, axis=-1)  # [N, K]
    ce = -jnp.sum(p * logq, axis=-1)  # [N]
    soft_ce = _masked_mean(ce, better)
    agree = (jnp.argmax(stored_logits, -1) == jnp.argmax(new_logits, -1)).astype(ce.dtype)
    metrics = {
        "sc_loss": soft_ce,
        "sc_rate": _masked_mean(better.astype(ce.dtype), valid),
        "sc_agreement": _masked_mean(agree, valid),
    }
    return soft_ce, metrics
