"""The report apart from training: everything it shows comes from a run directory's files.

  rundir.py   loading a run directory or a Table 1 directory (`load_run`, `load_table1`)
  figures.py  the PNG figures
  video.py    the final policy's GIFs, rendered from `make_evaluate`'s recorded states
  report.py   report.md and the command line: ``python -m cdan_jax.analysis.report RUN_DIR``
"""
