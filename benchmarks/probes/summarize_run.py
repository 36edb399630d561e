"""One JSON line summarising a finished (or killed) run directory: results plus per-stage metric means.

    python benchmarks/probes/summarize_run.py RUN_DIR NAME [--wall SECONDS] >> probes.jsonl

Per-stage means are over the last quarter of each stage's iterations (the end of the stage is
what the evaluation after it sees); every numeric metric of metrics.jsonl is summarised.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from cdan_jax.runfiles import parse_metrics_rows, read_metrics_text


def read_metrics(run_dir: Path) -> list[dict]:
    """metrics.jsonl's (or metrics.jsonl.xz's, .gz's) readable rows ([] without the file); a line a kill
    cut short is skipped, as the report skips it."""
    return parse_metrics_rows(read_metrics_text(run_dir) or "")[0]


def summarize(run_dir: Path, name: str, wall: float | None = None) -> dict:
    out: dict = {"name": name, "run_dir": str(run_dir), "wall_s": wall}
    cfg = run_dir / "config.json"
    if cfg.is_file():
        out["config"] = json.loads(cfg.read_text())
    res = run_dir / "results.json"
    if res.is_file():
        out["results"] = json.loads(res.read_text())
    rows = read_metrics(run_dir)
    by_stage = defaultdict(list)
    for r in rows:
        by_stage[r["stage"]].append(r)
    stages = {}
    for s, rs in sorted(by_stage.items()):
        tail = rs[-max(1, len(rs) // 4):]
        keys = [k for k, v in tail[0].items() if isinstance(v, (int, float)) and k not in ("stage", "iteration")]
        with warnings.catch_warnings():  # a metric NaN all along (a maze not in the stage) stays NaN, quietly
            warnings.simplefilter("ignore", RuntimeWarning)
            stages[str(s)] = {k: float(np.nanmean([r[k] for r in tail if isinstance(r.get(k), (int, float))]))
                              for k in keys}
    out["stage_metric_means"] = stages
    out["iterations_logged"] = len(rows)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("name")
    ap.add_argument("--wall", type=float, default=None)
    a = ap.parse_args(argv)
    print(json.dumps(summarize(a.run_dir, a.name, a.wall)))


if __name__ == "__main__":
    main()
