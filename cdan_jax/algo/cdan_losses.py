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
    pred_states: jax.Array, real_states: jax.Array, mask: jax.Array, reduction: str = "mean"
) -> jax.Array:
    """Equation 4: L1 between predicted and real next states.

    The absolute error is reduced over the state dimension by ``reduction`` and averaged
    over the valid (``mask == 1``) entries, so padding after an episode end does not
    dilute the loss. ``"mean"`` over the S dimensions is the authors' code
    (``reduce_mean(abs(spred - S), axis=1)``, weight 10); ``"sum"`` is the paper's
    ``||s_hat - s||_1``, S times heavier at the same weight.

    Args:
        pred_states: ``[..., S]`` predicted ``s_hat_t``.
        real_states: ``[..., S]`` observed ``s_t``.
        mask: ``[...]`` 0/1.
        reduction: ``"mean"`` | ``"sum"`` over S (static).

    Returns:
        scalar loss (0 when the mask is empty).
    """
    err = jnp.abs(pred_states - real_states)
    if reduction == "mean":
        l1 = jnp.mean(err, axis=-1)
    elif reduction == "sum":
        l1 = jnp.sum(err, axis=-1)  # [...]
    else:
        raise ValueError(f"reduction must be 'mean' or 'sum'; got {reduction!r}")
    return _masked_mean(l1, mask)


def _clip_ce(ce: jax.Array, clip: float) -> jax.Array:
    """Per-example CE clipped to ``<= clip``; ``clip <= 0`` means no clip (static)."""
    return jnp.minimum(ce, clip) if clip > 0 else ce


def per_step_diversity_loss(
    step_logits: jax.Array,
    labels: jax.Array,
    mask: jax.Array,
    clip: float = 0.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The authors' discriminator loss: cross entropy at EVERY valid step of a window.

    Their decoder applies ``softmax_cross_entropy`` to the LSTM's per-step logits with the
    task one-hot repeated over the window, clipped to [-5, 5], then averages. Because the
    LSTM is causal, step t's logits classify the prefix ``s_1..s_t``.

    Args:
        step_logits: ``[N, L, K]`` per-step logits (`TrajectoryDiscriminator.per_step_logits`).
        labels: ``[N]`` int class.
        mask: ``[N, L]`` 0/1 valid steps.
        clip: per-step CE upper bound; ``<= 0`` = none.

    Returns:
        ``(loss, metrics)`` as `diversity_loss`; accuracy and entropy are per valid step.
    """
    return _classification_loss(step_logits, jnp.broadcast_to(labels[:, None], mask.shape), mask, clip)


def diversity_reward(step_logits: jax.Array, labels: jax.Array, mask: jax.Array) -> jax.Array:
    """Intrinsic reward of the DIAYN / VALOR kind: ``log q(c | s_1..s_t) - log p(c)`` per step.

    Not in the paper: an option that makes the ACTOR itself diverse by rewarding
    trajectories the discriminator can attribute to their context. ``p(c)`` is the batch's
    own share of windows with context c (the stage's task distribution as sampled), as in
    DIAYN's ``- log p(z)``: a discriminator no better than that prior gives 0 on average. A
    fixed ``+ log K`` over all K outputs would instead pay every step ``log(K / seen)`` more
    while few mazes are seen, a survival bonus in disguise. Masked steps get 0.

    A discriminator better than chance still pays up to ``log(1 / p(c))`` a step (``log k``
    for k equally likely contexts), so the reward is a bonus for every step alive, and an
    episode that enters the goal cell ends it (on the GPU it reached 1.63 a step unweighted with
    seven mazes, and the goal-cell rate fell: ``benchmarks/results/cdan_probes/
    seeds_gpu_s106_108/README.md``). One worse than the prior charges every step instead: an
    untrained one, its mass spread over all K outputs, gives about ``-log K`` at the start of
    stage 1, and a new maze is at first misattributed. ``center_per_context_step`` removes
    either on average.

    Args:
        step_logits: ``[N, L, K]`` discriminator per-step logits on REAL states.
        labels: ``[N]`` int context class.
        mask: ``[N, L]`` 0/1.

    Returns:
        ``[N, L]`` reward (no gradient).
    """
    K = step_logits.shape[-1]
    labels = labels.astype(jnp.int32)
    logp = jax.nn.log_softmax(jax.lax.stop_gradient(step_logits), axis=-1)
    lp = jnp.take_along_axis(logp, labels[:, None, None], axis=-1)[..., 0]
    prior = jnp.bincount(labels, length=K) / labels.shape[0]  # [K]
    return (lp - jnp.log(prior[labels])[:, None]) * mask.astype(lp.dtype)


def center_per_context_step(reward: jax.Array, mask: jax.Array, labels: jax.Array, num_classes: int) -> jax.Array:
    """``reward`` less, at each step t of the window, its mean over the windows of the same
    context unmasked at t.

    For ``diversity_reward_center="context_step_mean"``. Per step, because the discriminator's
    LSTM restarts at each window's start, so its confidence, and the reward, change with t: one
    mean over all steps would leave some steps charged and others paid. Per context, because the
    policy sees its context: with one mean over all mazes, a maze the discriminator misattributes
    (the new one, at a stage's start) would still charge every step alive in that maze, and the
    others pay for it. So within a window, the reward at every t averages 0 over the windows of
    that context alive at t, and so does what remains of it from any t (a window alive at a
    later step was alive at every earlier one): staying alive earns nothing on average, and a
    step more typical of its context than that context's other windows is paid. Across the
    unroll's end, GAE carries the next window's reward back through the value; the next window's
    first steps pool continuing episodes with fresh ones, so a small remainder can cross it.

    Args:
        reward: ``[N, L]`` (masked steps 0): N windows of one seed's batch.
        mask: ``[N, L]`` 0/1.
        labels: ``[N]`` int context class of each window.
        num_classes: K, the number of context classes.

    Returns:
        ``[N, L]``, masked steps 0; a (context, step) no window reaches has nothing to centre.
    """
    mask = mask.astype(reward.dtype)
    onehot = jax.nn.one_hot(labels, num_classes, dtype=reward.dtype)  # [N, K]
    sums = onehot.T @ (reward * mask)  # [K, L]
    counts = onehot.T @ mask  # [K, L]
    means = sums / jnp.maximum(counts, 1.0)
    return (reward - means[labels]) * mask


def hidden_state_correction_loss(
    stored_hidden: jax.Array,
    new_hidden: jax.Array,
    stored_mask: jax.Array,
    new_mask: jax.Array,
    better_mask: jax.Array,
    reduction: str = "mean",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Self-correction as in the authors' code: the L2 distance between the discriminator's
    LSTM hidden states on the stored (real) window and on the new predicted window.

    ``h_loss = sum_t ||h'_t - h_hat_t||_2`` over steps valid in both windows, only where
    the stored window was better. ``reduction`` "mean" (the default) divides by the number of
    those steps, so the weight does not scale with the batch; "sum" is the authors' code (their
    weight 0.0033 on a sum over 64 windows x 100 steps: about 0.0033 x 6400 x the share of
    counted steps on the mean). Gradient flows into ``new_hidden`` only (the policy / critic side).

    Args:
        stored_hidden: ``[N, L, H]`` D's LSTM states on tau' (no gradient taken).
        new_hidden: ``[N, L, H]`` D's LSTM states on the new predicted window.
        stored_mask, new_mask: ``[N, L]`` 0/1.
        better_mask: ``[N]`` bool, stored return > new return.
        reduction: "mean" or "sum" over the counted steps.

    Returns:
        ``(loss, metrics)``: ``sc_hidden_l2`` is the mean whatever the reduction, and
        ``sc_counted_steps`` the number of steps counted.
    """
    diff = jax.lax.stop_gradient(stored_hidden) - new_hidden
    # sqrt'(0) is infinite: a tiny floor keeps the gradient finite where the states coincide
    dist = jnp.sqrt(jnp.sum(jnp.square(diff), axis=-1) + 1e-12)  # [N, L]
    m = stored_mask * new_mask * better_mask.astype(stored_mask.dtype)[:, None]
    mean = _masked_mean(dist, m)
    if reduction == "mean":
        loss = mean
    elif reduction == "sum":
        loss = jnp.sum(dist * m)
    else:  # as `state_prediction_loss`: an unknown reduction is an error, not a sum
        raise ValueError(f"reduction must be 'mean' or 'sum'; got {reduction!r}")
    return loss, {"sc_hidden_l2": mean, "sc_counted_steps": jnp.sum(m)}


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
    return _classification_loss(logits, labels, mask, clip)


def _classification_loss(logits, labels, mask, clip):
    """Masked mean (clipped) cross entropy of ``logits [..., K]`` against ``labels [...]``, and
    its metrics; `diversity_loss` and `per_step_diversity_loss` differ only in the leading dims."""
    logp = jax.nn.log_softmax(logits, axis=-1)  # [..., K]
    ce = -jnp.take_along_axis(logp, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]  # [...]
    loss = _masked_mean(_clip_ce(ce, clip), mask)
    correct = (jnp.argmax(logits, axis=-1) == labels).astype(logits.dtype)
    entropy = -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    metrics = {
        "disc_loss": loss,
        "disc_accuracy": _masked_mean(correct, mask),
        "disc_entropy": _masked_mean(entropy, mask),
        "disc_clip_frac": _masked_mean((ce >= clip).astype(ce.dtype), mask) if clip > 0 else jnp.zeros(()),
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


def self_imitation_loss(
    log_probs: jax.Array, stored_mask: jax.Array, better: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Beyond the paper (self-imitation, Oh et al. 2018): the actor's negative log-likelihood of
    a memory window's stored actions, on the windows the trainer's gate takes (by default those
    whose stored return beats the new rollout's from the same start, eq. 5's condition,
    :func:`self_correction_mask`; or `self_correction.value_gate`).

    Args:
        log_probs: ``[N, L]`` log pi(a'_t | s'_t) of the stored actions at the stored observations.
        stored_mask: ``[N, L]`` the stored window's mask (steps inside its first episode).
        better: ``[N]`` bool, the window is imitated (its slot was filled and the gate took it).

    Returns:
        ``(nll, metrics)``: ``nll`` the mean of ``-log_probs`` over the steps where
        ``stored_mask * better`` is 1 (0 when there are none); metrics ``imitation_nll`` (the same)
        and ``imitation_windows`` (how many windows are imitated).
    """
    w = stored_mask * better[:, None].astype(stored_mask.dtype)
    nll = _masked_mean(-log_probs, w)
    return nll, {"imitation_nll": nll, "imitation_windows": jnp.sum(better.astype(jnp.float32))}
