"""The host side of a run: the curriculum loop and what it reads and writes.

  loop.py         `run_training`: stages, logging, evaluation, Ctrl-C, resume
  checkpoints.py  `Checkpoints` (orbax): save, restore, fall back past unreadable checkpoints
  results.py      results.json / .csv / .md: continual metrics, 95% intervals
  directory.py    the run directory: its default name, the refusal check, its creation
  table1.py       Table 1: the four models over seeds (``python -m cdan_jax.run.table1``)
"""
