"""The algorithm on device: one fused, jitted training iteration and the evaluation.

  rollout.py          the rollout -> `Transition` and its episode statistics
  ppo_losses.py       PPO: GAE and the clipped-surrogate loss
  cdan_losses.py      CDAN's loss terms: diversity exploration, self-correction, diversity reward
  buffer.py           the self-correction memory (a device-resident buffer of windows, ring or random eviction)
  self_correction.py  the memory's side of self-correction: replay, windows, replacement, insertion
  evaluation.py       SD / % NSD and the batched evaluation over all mazes
  trainer.py          `Trainer`: the iteration as phases, compiled once for all stages
"""
