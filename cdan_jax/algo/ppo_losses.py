"""PPO pieces for cdan_jax: GAE and the clipped-surrogate loss.

Pure functions in the brax / PureJaxRL style: arrays in, ``(loss, metrics)``
out, no hidden state. CDAN-specific terms live in ``cdan_jax.algo.cdan_losses``;
``ppo_loss`` stays plain PPO and the trainer adds other terms by calling the
networks itself.

See: https://arxiv.org/abs/1707.06347 (PPO), https://arxiv.org/abs/1506.02438 (GAE).
"""

from __future__ import annotations

from typing import Tuple

import flax
import jax
import jax.numpy as jnp

from cdan_jax.agent.networks import Networks, gaussian_entropy, gaussian_log_prob

Metrics = dict[str, jax.Array]


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminations: jax.Array,
    dones: jax.Array,
    gamma: float | jax.Array = 0.99,
    gae_lambda: float | jax.Array = 0.95,
) -> Tuple[jax.Array, jax.Array]:
    """Generalised Advantage Estimation over a time-major rollout.

    Termination and truncation are kept apart on purpose: a time-limit
    truncation is not a property of the MDP, so its last step still bootstraps
    from V(s'_t) of the true (pre-reset) final observation; only a true
    termination zeroes the bootstrap. Either way the recursion is cut, because
    step t+1 of the buffer belongs to a new episode.

        delta_t = r_t + gamma * (1 - term_t) * next_values_t - values_t
        A_t     = delta_t + gamma * lambda * (1 - done_t) * A_{t+1}
        returns = A + values

    Taking ``next_values`` per step (instead of ``values[t+1]`` plus one
    bootstrap value) is what makes truncation bootstrapping exact: after an
    auto-reset ``values[t+1]`` is V of the *new* episode's first state.

    Args:
      rewards: [T, B] r_t.
      values: [T, B] V(s_t).
      next_values: [T, B] V(s'_t), s'_t the true next observation of step t.
      terminations: [T, B] 1.0 where the episode truly ended at t.
      dones: [T, B] 1.0 where the episode ended for any reason at t
        (termination or truncation); must be 1 wherever ``terminations`` is.
      gamma: discount.
      gae_lambda: GAE lambda.

    Returns:
      (advantages [T, B], returns [T, B]), both wrapped in stop_gradient: they
      are regression / weighting targets, never something to differentiate.
    """
    rewards = jnp.asarray(rewards, jnp.float32)
    values = jnp.asarray(values, jnp.float32)
    next_values = jnp.asarray(next_values, jnp.float32)
    not_term = 1.0 - jnp.asarray(terminations, jnp.float32)
    not_done = 1.0 - jnp.asarray(dones, jnp.float32)

    deltas = rewards + gamma * not_term * next_values - values

    def step(next_adv, xs):
        delta_t, not_done_t = xs
        adv = delta_t + gamma * gae_lambda * not_done_t * next_adv
        return adv, adv

    # A_T = 0 beyond the rollout: the last step's bootstrap is already in delta
    # through next_values, so nothing else is needed at the boundary.
    _, advantages = jax.lax.scan(
        step, jnp.zeros_like(deltas[0]), (deltas, not_done), reverse=True
    )
    returns = advantages + values
    return jax.lax.stop_gradient(advantages), jax.lax.stop_gradient(returns)


@flax.struct.dataclass
class PPOBatch:
    """One PPO minibatch; every field has leading dims [N] (time x envs, flattened).

    Attributes:
      obs: [N, obs_size] observations the actions were taken in.
      actions: [N, A] raw (unclipped) sampled actions.
      log_probs: [N] log pi_old(a|s) at collection time.
      values: [N] V_old(s) at collection time (used for value clipping).
      advantages: [N] GAE advantages (un-normalised).
      returns: [N] value targets, advantages + values.
    """

    obs: jax.Array
    actions: jax.Array
    log_probs: jax.Array
    values: jax.Array
    advantages: jax.Array
    returns: jax.Array


def ppo_loss(
    policy_params,
    value_params,
    networks: Networks,
    batch: PPOBatch,
    *,
    clip_eps: float | jax.Array,
    value_coef: float | jax.Array,
    entropy_coef: float | jax.Array,
    normalize_advantages: bool = True,
    clip_value: bool = False,
) -> Tuple[jax.Array, Metrics]:
    """PPO clipped-surrogate loss with value regression and an entropy bonus.

        total_loss = policy_loss + value_coef * value_loss - entropy_coef * entropy

    ``clip_eps``, ``value_coef`` and ``entropy_coef`` are used only
    arithmetically, so they may be traced jnp scalars (e.g. scheduled inside a
    jitted update) without recompiling. ``normalize_advantages`` and
    ``clip_value`` change the graph and must be static Python bools; so is
    ``networks`` (hashable) when jitting with ``static_argnames``.

    Args:
      policy_params: flax variables of ``networks.policy``.
      value_params: flax variables of ``networks.value``.
      networks: the ``Networks`` from ``make_networks``.
      batch: a ``PPOBatch`` with leading dims [N].
      clip_eps: PPO ratio clip epsilon (also the value clip range when
        ``clip_value``).
      value_coef: weight of the value loss.
      entropy_coef: weight of the entropy bonus.
      normalize_advantages: standardise advantages over this minibatch.
      clip_value: PPO2-style clipped value loss around ``batch.values``.

    Returns:
      (total_loss, metrics) with scalar metrics ``total_loss``, ``policy_loss``,
      ``value_loss`` (unweighted), ``entropy`` (mean, unweighted),
      ``approx_kl`` and ``clip_fraction``.
    """
    out = networks.policy.apply(policy_params, batch.obs)
    new_log_probs = gaussian_log_prob(out.mean, out.log_std, batch.actions)  # [N]
    values = networks.value_apply(value_params, batch.obs)  # [N]

    advantages = batch.advantages
    if normalize_advantages:
        # Per-minibatch standardisation keeps the policy step size independent
        # of the reward scale.
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

    # --- policy: clipped surrogate -----------------------------------------
    log_ratio = new_log_probs - batch.log_probs
    ratio = jnp.exp(log_ratio)
    surr_unclipped = ratio * advantages
    surr_clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    # min() makes this a pessimistic bound: moving the ratio past the clip
    # range can never improve the objective.
    policy_loss = -jnp.mean(jnp.minimum(surr_unclipped, surr_clipped))

    # --- value ---------------------------------------------------------------
    v_err = jnp.square(values - batch.returns)
    if clip_value:
        # PPO2 (baselines) style: keep V within clip_eps of its collection-time
        # value and take the worse of the two errors.
        v_clipped = batch.values + jnp.clip(values - batch.values, -clip_eps, clip_eps)
        v_err = jnp.maximum(v_err, jnp.square(v_clipped - batch.returns))
    value_loss = 0.5 * jnp.mean(v_err)

    # --- entropy bonus ---------------------------------------------------------
    entropy = jnp.mean(gaussian_entropy(out.log_std))

    total_loss = policy_loss + value_coef * value_loss - entropy_coef * entropy

    # Diagnostics only; no gradient should flow through them.
    log_ratio_sg = jax.lax.stop_gradient(log_ratio)
    ratio_sg = jnp.exp(log_ratio_sg)
    # k3 estimator (Schulman): unbiased and >= 0 for each sample.
    approx_kl = jnp.mean((ratio_sg - 1.0) - log_ratio_sg)
    clip_fraction = jnp.mean(
        (jnp.abs(ratio_sg - 1.0) > clip_eps).astype(jnp.float32)
    )

    metrics = {
        "total_loss": total_loss,
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": approx_kl,
        "clip_fraction": clip_fraction,
    }
    return total_loss, metrics
