"""``python -m cdan_jax.report`` still works for older commands and notes: it is the report's
command line, `cdan_jax.analysis.report.main` (the report's code lives in cdan_jax/analysis/)."""

from cdan_jax.analysis.report import main

__all__ = ["main"]

if __name__ == "__main__":
    raise SystemExit(main())
