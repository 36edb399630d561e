"""The learned functions: the actor-critic with its next-state head, and the trajectory discriminator.

  networks.py       actor-critic MLPs (flax), the next-state head, diagonal-Gaussian helpers
  discriminator.py  the LSTM trajectory discriminator (window -> task logits)
"""
