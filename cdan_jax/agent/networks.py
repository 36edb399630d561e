"""Actor-critic networks for cdan_jax (flax.linen), plus diagonal-Gaussian helpers.

Conventions
-----------
* All modules act on the last axis only, so observations may carry any leading
  batch dims: ``obs [..., obs_size]`` -> outputs ``[..., *]``. This is what lets
  the trainer apply them to a time-major rollout ``[T, B, obs]`` or to a
  flattened minibatch ``[N, obs]`` without reshaping.
* Initialisation follows PureJaxRL / OpenAI baselines: orthogonal kernels with
  gain sqrt(2) on hidden layers, 0.01 on the policy-mean output (so the initial
  policy is ~zero-mean and its exploration is set by ``init_log_std`` alone),
  1.0 on the value output, zero biases.
* The policy and value functions are two separate MLPs (baselines'
  ``value_network='copy'``): no shared trunk, so the value loss cannot disturb
  the policy features.

CDAN state head
---------------
CDAN's model predicts the next state besides the action distribution. Where the
linear next-state head sits is ``state_head`` (`STATE_HEADS`):

* ``"critic"`` (the authors' code: ``sf = fc(vf_latent, 'sf')`` in baselines'
  ``PolicyWithValue``, with ``value_network='copy'``): on the value MLP's trunk.
  The L1 loss (eq. 4), the policy side of eq. 3 and self-correction then train
  the critic's copy; the actor gets PPO's gradient only.
* ``"separate"``: its own MLP (``params["state"]``); nothing else shares it.
* ``"actor"`` (the paper's wording, "our policy predicts the next state"): on the
  policy trunk, so every loss on the prediction also moves the action features.

`Networks.state_apply` gives the prediction whichever subtree holds it, and
`Networks.state_owner` names that subtree (``"policy" | "value" | "state"``).
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Sequence

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, orthogonal

_LOG_2PI = math.log(2.0 * math.pi)

_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": nn.tanh,
    "relu": nn.relu,
    "swish": nn.swish,
    "elu": nn.elu,
}


def get_activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """Maps an activation name ("tanh" | "relu" | "swish" | "elu") to its function."""
    try:
        return _ACTIVATIONS[name]
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; expected one of {sorted(_ACTIVATIONS)}"
        ) from None


@flax.struct.dataclass
class PolicyOutput:
    """What the policy returns. A pytree, so it passes through jit/vmap/scan.

    Attributes:
      mean: [..., A] mean of the (unsquashed) Gaussian action distribution.
      log_std: [..., A] log standard deviation; a state-independent learned
        vector broadcast to ``mean``'s shape.
      state_pred: [..., S] next-state prediction, or None when the network was
        built with ``state_pred_size=0`` (None is an empty pytree node).
    """

    mean: jax.Array
    log_std: jax.Array
    state_pred: Optional[jax.Array] = None


class _Trunk(nn.Module):
    """Plain MLP trunk: Dense(h) -> act for every h in ``hidden_sizes``."""

    hidden_sizes: Sequence[int]
    activation: str

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = get_activation(self.activation)
        for i, h in enumerate(self.hidden_sizes):
            x = nn.Dense(
                h,
                kernel_init=orthogonal(np.sqrt(2.0)),
                bias_init=constant(0.0),
                name=f"hidden_{i}",
            )(x)
            x = act(x)
        return x


class PolicyNetwork(nn.Module):
    """Gaussian policy with an optional next-state prediction head.

    This is CDAN's ``pi(s_hat_t, a_t | s_{t-1}, c)``. The state head (when
    ``state_pred_size > 0``) is a linear layer on the policy trunk, so it is a
    function of the policy parameters: gradients of a loss on ``state_pred``
    reach both the head and the trunk layers (``hidden_*``), but not the
    ``mean`` head or ``log_std``.

    Parameter tree (under ``params``): ``trunk/hidden_{i}``, ``mean``,
    ``log_std`` [A], and ``state_pred`` if enabled.

    Attributes:
      action_size: A, the action dimension.
      state_pred_size: S; 0 = no state head (baseline PPO).
      hidden_sizes: widths of the trunk's hidden layers.
      activation: "tanh" | "relu" | "swish" | "elu".
      init_log_std: initial value of every entry of ``log_std``.
    """

    action_size: int
    state_pred_size: int = 0
    hidden_sizes: Sequence[int] = (64, 64)
    activation: str = "tanh"
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> PolicyOutput:
        """obs [..., obs_size] -> PolicyOutput(mean [..., A], log_std [..., A], state_pred [..., S] | None)."""
        h = _Trunk(self.hidden_sizes, self.activation, name="trunk")(obs)
        mean = nn.Dense(
            self.action_size,
            kernel_init=orthogonal(0.01),
            bias_init=constant(0.0),
            name="mean",
        )(h)
        # State-independent log-std (PPO/baselines style): one learned scalar per
        # action dim, broadcast over the batch so downstream code sees [..., A].
        log_std = self.param(
            "log_std", constant(self.init_log_std), (self.action_size,)
        )
        log_std = jnp.broadcast_to(log_std, mean.shape)
        state_pred = None
        if self.state_pred_size > 0:
            # Reads the same trunk features as the mean head, so the prediction
            # loss shapes the policy representation (CDAN's intent).
            state_pred = _state_head(h, self.state_pred_size)
        return PolicyOutput(mean=mean, log_std=log_std, state_pred=state_pred)


STATE_HEADS = ("critic", "separate", "actor")


def _state_head(h: jax.Array, size: int) -> jax.Array:
    return nn.Dense(size, kernel_init=orthogonal(1.0), bias_init=constant(0.0), name="state_pred")(h)


class ValueNetwork(nn.Module):
    """State-value MLP, separate from the policy: obs [..., obs_size] -> (V [...], state_pred [..., S] | None).

    With ``state_pred_size > 0`` a linear next-state head reads the value trunk
    (``state_head="critic"``, the authors' placement).
    """

    hidden_sizes: Sequence[int] = (64, 64)
    activation: str = "tanh"
    state_pred_size: int = 0

    @nn.compact
    def __call__(self, obs: jax.Array):
        h = _Trunk(self.hidden_sizes, self.activation, name="trunk")(obs)
        v = nn.Dense(
            1, kernel_init=orthogonal(1.0), bias_init=constant(0.0), name="value"
        )(h)
        pred = _state_head(h, self.state_pred_size) if self.state_pred_size > 0 else None
        return jnp.squeeze(v, axis=-1), pred


class StatePredictor(nn.Module):
    """Next-state MLP of its own (``state_head="separate"``): obs [..., obs_size] -> [..., S]."""

    state_pred_size: int
    hidden_sizes: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        h = _Trunk(self.hidden_sizes, self.activation, name="trunk")(obs)
        return _state_head(h, self.state_pred_size)


@flax.struct.dataclass
class Networks:
    """The policy and value modules plus their sizes.

    Every field is static (``pytree_node=False``) and the object is frozen and
    hashable, so it can be either a ``static_argnames`` entry of ``jax.jit`` or
    an ordinary argument (it is then a pytree with no leaves).
    """

    policy: PolicyNetwork = flax.struct.field(pytree_node=False)
    value: ValueNetwork = flax.struct.field(pytree_node=False)
    obs_size: int = flax.struct.field(pytree_node=False)
    action_size: int = flax.struct.field(pytree_node=False)
    state_pred_size: int = flax.struct.field(pytree_node=False, default=0)
    state_head: str = flax.struct.field(pytree_node=False, default="actor")
    state: Optional[StatePredictor] = flax.struct.field(pytree_node=False, default=None)

    @property
    def state_owner(self) -> Optional[str]:
        """The params subtree holding the next-state head: "policy" | "value" | "state" (None: no head)."""
        if self.state_pred_size == 0:
            return None
        return {"actor": "policy", "critic": "value", "separate": "state"}[self.state_head]

    def init(self, key: jax.Array) -> dict:
        """Returns ``{"policy": params, "value": params[, "state": params]}`` (flax variables dicts)."""
        k_pi, k_v, k_s = jax.random.split(key, 3)
        dummy = jnp.zeros((1, self.obs_size), jnp.float32)
        params = {
            "policy": self.policy.init(k_pi, dummy),
            "value": self.value.init(k_v, dummy),
        }
        if self.state is not None:
            params["state"] = self.state.init(k_s, dummy)
        return params

    def policy_apply(self, policy_params, obs: jax.Array) -> PolicyOutput:
        """obs [..., obs_size] -> PolicyOutput (``state_pred`` only with ``state_head="actor"``)."""
        return self.policy.apply(policy_params, obs)

    def value_apply(self, value_params, obs: jax.Array) -> jax.Array:
        """obs [..., obs_size] -> V [...]."""
        return self.value.apply(value_params, obs)[0]

    def value_and_state_apply(self, params: dict, obs: jax.Array):
        """(V [...], next-state prediction [..., S] or None) from the FULL params dict; with the
        head on the critic one pass of the value MLP gives both."""
        if self.state_owner == "value":
            return self.value.apply(params["value"], obs)
        v = self.value_apply(params["value"], obs)
        return v, (None if self.state_owner is None else self.state_apply(params, obs))

    def state_apply(self, params: dict, obs: jax.Array) -> jax.Array:
        """Next-state prediction from the FULL params dict: obs [..., obs_size] -> [..., S]."""
        owner = self.state_owner
        if owner is None:
            raise ValueError("these networks have no next-state head (state_pred_size=0)")
        if owner == "policy":
            return self.policy.apply(params["policy"], obs).state_pred
        if owner == "value":
            return self.value.apply(params["value"], obs)[1]
        return self.state.apply(params["state"], obs)


def make_networks(
    obs_size: int,
    action_size: int,
    state_pred_size: int = 0,
    hidden_sizes: Sequence[int] = (64, 64),
    activation: str = "tanh",
    init_log_std: float = 0.0,
    state_head: str = "actor",
    value_hidden_sizes: Sequence[int] = (),
) -> Networks:
    """Builds the policy and value MLPs, with a next-state head of size ``state_pred_size``
    (0 = none) placed by ``state_head`` (`STATE_HEADS`; see the module docstring).
    ``value_hidden_sizes`` gives the value MLP its own widths (empty: ``hidden_sizes``)."""
    get_activation(activation)  # fail fast on a typo, not at first init
    if state_head not in STATE_HEADS:
        raise ValueError(f"unknown state_head {state_head!r}; expected one of {STATE_HEADS}")
    # Tuple, not list: modules must stay hashable for jit's static args.
    hidden_sizes = tuple(int(h) for h in hidden_sizes)
    policy = PolicyNetwork(
        action_size=action_size,
        state_pred_size=state_pred_size if state_head == "actor" else 0,
        hidden_sizes=hidden_sizes,
        activation=activation,
        init_log_std=init_log_std,
    )
    value = ValueNetwork(hidden_sizes=tuple(int(h) for h in value_hidden_sizes) or hidden_sizes,
                         activation=activation,
                         state_pred_size=state_pred_size if state_head == "critic" else 0)
    state = (StatePredictor(state_pred_size, hidden_sizes, activation)
             if state_pred_size > 0 and state_head == "separate" else None)
    return Networks(
        policy=policy,
        value=value,
        obs_size=obs_size,
        action_size=action_size,
        state_pred_size=state_pred_size,
        state_head=state_head,
        state=state,
    )


def gaussian_log_prob(
    mean: jax.Array, log_std: jax.Array, action: jax.Array
) -> jax.Array:
    """Log density of a diagonal Gaussian, summed over the action dim.

    Args:
      mean: [..., A].
      log_std: [..., A] (or anything broadcastable to it, e.g. [A]).
      action: [..., A], the raw (unclipped) action.

    Returns:
      [...] log pi(action).
    """
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian, summed over the action dim: log_std [..., A] -> [...]."""
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def gaussian_kl(p: PolicyOutput, q: PolicyOutput) -> jax.Array:
    """KL(p || q) of two diagonal Gaussians, summed over the action dim: [..., A] -> [...]."""
    var_p, var_q = jnp.exp(2 * p.log_std), jnp.exp(2 * q.log_std)
    return 0.5 * jnp.sum(var_p / var_q + jnp.square(q.mean - p.mean) / var_q - 1.0
                         + 2.0 * (q.log_std - p.log_std), axis=-1)


def sample_action(key: jax.Array, out: PolicyOutput) -> jax.Array:
    """Draws an unclipped Gaussian action [..., A] from ``out``.

    The env clips to [-1, 1]; the log-prob used by PPO is that of this unclipped
    sample (as in baselines), so store this value, not the clipped one.
    """
    eps = jax.random.normal(key, out.mean.shape, out.mean.dtype)
    return out.mean + jnp.exp(out.log_std) * eps
