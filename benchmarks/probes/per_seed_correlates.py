"""Which per-seed training metrics move with a seed's outcome, in a several-seed run.

A several-seed run logs its PPO, discriminator, fall/goal and log-std metrics per seed under each
metrics.jsonl row's ``per_seed`` (`cdan_jax.run.loop.iteration_row`). This script averages each of
them over each stage's iterations (``[S, stages]`` per metric) and reports, over seeds, the Pearson
correlation of a stage's value with the seed's final maze average and with its gain in the last
stage (results.json's ``nsd_matrix_per_seed``, the average over mazes after the last stage minus
after the one before).

Descriptive only: with six seeds a correlation needs |r| > 0.81 for p < 0.05 (two-sided), and dozens
of metrics x stages are read at once, so a few such values arise by chance. It tells which
metrics to look at next, not what causes a spread.

    python benchmarks/probes/per_seed_correlates.py NAME=RUN_DIR [NAME=RUN_DIR ...] [--stage 7] [--out F.json]
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

from benchmarks.probes.shaft_readout import pearson
from benchmarks.probes.summarize_run import read_metrics
from cdan_jax.run.results import continual_metrics


def per_seed_stage_means(rows: list[dict], n_stages: int) -> dict[str, np.ndarray]:
    """Each ``per_seed`` metric averaged over each stage's iterations: {key: [S, n_stages]} (NaN for a
    stage with no row; NaN values within a stage are skipped). rows: metrics.jsonl rows with 1-based
    ``stage`` and ``per_seed`` {key: [S]}; rows without ``per_seed`` are skipped."""
    acc: dict[str, list[list[np.ndarray]]] = {}
    for r in rows:
        ps = r.get("per_seed")
        if not ps:
            continue
        s = int(r["stage"]) - 1
        if not 0 <= s < n_stages:
            raise ValueError(f"row stage {r['stage']} outside 1..{n_stages}")
        for key, vals in ps.items():
            acc.setdefault(key, [[] for _ in range(n_stages)])[s].append(np.asarray(vals, np.float64))
    out = {}
    for key, per_stage in acc.items():
        n_seeds = {len(v) for stage in per_stage for v in stage}
        if len(n_seeds) != 1:
            raise ValueError(f"per_seed/{key}: seed counts {sorted(n_seeds)} differ between rows")
        n = n_seeds.pop()
        cols = []
        for stage in per_stage:
            if stage:
                with warnings.catch_warnings():  # an all-NaN column's 'Mean of empty slice': NaN is the answer
                    warnings.simplefilter("ignore", RuntimeWarning)
                    cols.append(np.nanmean(np.stack(stage), axis=0))
            else:
                cols.append(np.full(n, np.nan))
        out[key] = np.stack(cols, axis=1)  # [S, stages]
    return out


def finite_pearson(x, y) -> float:
    """`shaft_readout.pearson` over the seeds where both values are finite (a metric a stage never
    logged for a seed is NaN there)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    return pearson(x[ok], y[ok])


def correlates(run_dir: Path) -> dict:
    """One run directory's read-out: per-seed outcomes and, per metric, the stage means [S, stages]
    and their correlations with the final average and the last-stage gain, per stage."""
    res = json.loads((run_dir / "results.json").read_text())
    m = 100 * np.asarray(res["nsd_matrix_per_seed"], np.float64)  # [S, stages, mazes]
    final = np.array([continual_metrics(ms)["average_nsd"] for ms in m])  # [S], Table 1's final average
    # the last stage's gain in that average: the same maze mean after the stage before
    gain = final - m[:, -2].mean(axis=-1) if m.shape[1] >= 2 else np.full(len(final), np.nan)
    means = per_seed_stage_means(read_metrics(run_dir), m.shape[1])
    if not means:
        raise ValueError(f"{run_dir}: no metrics.jsonl row has per_seed (a one-seed run, or one logged "
                         "before per-seed logging)")
    metrics = {}
    for key, v in sorted(means.items()):
        if v.shape[0] != len(final):
            raise ValueError(f"{run_dir}: per_seed/{key} has {v.shape[0]} seeds, results.json {len(final)}")
        metrics[key] = {
            "stage_means": v.tolist(),
            "r_final": [finite_pearson(v[:, s], final) for s in range(v.shape[1])],
            "r_last_gain": [finite_pearson(v[:, s], gain) for s in range(v.shape[1])],
        }
    return {"run_dir": str(run_dir), "seeds": list(res["seeds"]), "final_average": final.tolist(),
            "last_stage_gain": gain.tolist(), "metrics": metrics}


def format_correlates(name: str, c: dict, stage: int) -> str:
    """A text table for one row at one stage (1-based): the metric's per-seed stage mean, r with the
    final average, r with the last-stage gain."""
    s = stage - 1
    lines = [f"== {name}: seeds {c['seeds']}",
             "  final average " + ", ".join(f"{x:.2f}" for x in c["final_average"]),
             "  last-stage gain " + ", ".join(f"{x:+.2f}" for x in c["last_stage_gain"]),
             f"  metric (mean over stage {stage}'s iterations, per seed) | r with final | r with last gain"]
    for key, d in c["metrics"].items():
        vals = [row[s] for row in d["stage_means"]]
        lines.append(f"  {key}: " + ", ".join(f"{x:.4g}" for x in vals)
                     + f" | {d['r_final'][s]:+.2f} | {d['r_last_gain'][s]:+.2f}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rows", nargs="+", help="NAME=RUN_DIR")
    ap.add_argument("--stage", type=int, default=None, help="stage printed (1-based; default the last)")
    ap.add_argument("--out", type=Path, default=None, help="write every stage's read-out as JSON here")
    a = ap.parse_args(argv)
    out = {}
    for spec in a.rows:
        name, sep, rd = spec.partition("=")
        if not sep:
            ap.error(f"{spec!r}: expected NAME=RUN_DIR")
        out[name] = correlates(Path(rd))
    for name, c in out.items():
        n_stages = len(next(iter(c["metrics"].values()))["r_final"])
        stage = a.stage or n_stages
        if not 1 <= stage <= n_stages:
            ap.error(f"--stage {stage}: the run has stages 1..{n_stages}")
        print(format_correlates(name, c, stage))
    if a.out:
        a.out.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
