"""Trajectory discriminator D_phi (paper section 3.2, Fig. 3).

D_phi recovers the task context from a window of (predicted or real) states: an LSTM runs over
the window, a dense layer maps each step's hidden state to class logits, and the per-step
logits are averaged over the valid steps of the window. The authors' code uses an LSTM of 128
units followed by a dense layer to task logits (``cppo2/decoder.py`` in ZhuFengdaaa/baselines).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


class TrajectoryDiscriminator(nn.Module):
    """D_phi: LSTM over a window of states -> per-step dense logits -> masked average pooling.

    Attributes:
        num_classes: number of context classes K (e.g. number of mazes).
        hidden_size: LSTM width.
    """

    num_classes: int
    hidden_size: int = 128

    @nn.compact
    def per_step_logits(self, states: jax.Array) -> jax.Array:
        """Per-step logits before pooling.

        Args:
            states: ``[N, L, S]``.

        Returns:
            ``[N, L, K]``. Causal: step t depends only on ``states[:, :t+1]``.
        """
        return self.per_step(states)[1]

    @nn.compact
    def per_step(self, states: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``states [N, L, S]`` -> (LSTM outputs ``[N, L, H]``, per-step logits ``[N, L, K]``).

        The LSTM outputs are what the authors' self-correction compares (their ``dec.h``).
        """
        # the cell's params sit where it is made, in this scope as "OptimizedLSTMCell_0" (the
        # checkpoints' layout); nn.RNN holds none, so a name on it (it had "lstm") names nothing
        hidden = nn.RNN(nn.OptimizedLSTMCell(self.hidden_size))(states)  # [N, L, H]
        return hidden, nn.Dense(self.num_classes, name="head")(hidden)  # [N, L, K]

    def __call__(self, states: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """Classify windows.

        Args:
            states: ``[N, L, S]`` float.
            mask: ``[N, L]`` 0/1 (float or bool), or None for all steps. Steps after the
                episode ended (mask 0) are excluded from the average; because the LSTM is
                causal they also cannot influence the valid steps.

        Returns:
            ``[N, K]`` logits. A window with an all-zero mask gets zero logits (finite, uniform
            softmax) since the sum is divided by ``max(count, 1)``.
        """
        logits = self.per_step_logits(states)  # [N, L, K]
        if mask is None:
            return jnp.mean(logits, axis=1)
        m = mask.astype(logits.dtype)[..., None]  # [N, L, 1]
        count = jnp.maximum(jnp.sum(m, axis=1), 1.0)  # [N, 1]
        return jnp.sum(logits * m, axis=1) / count
