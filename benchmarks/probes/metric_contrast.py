"""Training-log contrast of two probe rows (issue 10): which logged metrics separate them, per stage.

    python benchmarks/probes/metric_contrast.py A=DIR[+DIR...],DIR... B=DIR[+DIR...],DIR... [--out FILE.json]

Each row is a comma-separated list of units paired by position: unit i of A against unit i of B.
A unit is one run directory, or several joined by ``+`` whose means are averaged (a vmapped
two-seed run directory logs means over its seeds, so its partner is the two one-seed runs of the
same seeds, ``descw0_s101+descw0_s102``). Per stage and metric: the mean over the stage's logged
iterations of each unit (``--tail``: over the last share of them), A - B per pair, and the mean
difference with its 95% Student-t half-width over pairs; ``*`` marks a difference clear of zero.
Metrics absent or non-numeric are skipped.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json
import math
from pathlib import Path

import numpy as np

from benchmarks.probes.summarize_run import read_metrics
from cdan_jax.run.results import ci95_half_width

# What the SC-beside-DE question reads: the PPO step, the head, the discriminator, the memory, the env.
DEFAULT_METRICS = (
    "ppo/value_loss", "ppo/state_l1", "ppo/grad_norm_value", "ppo/grad_norm_policy", "ppo/approx_kl",
    "ppo/entropy", "train/policy_log_std", "disc/aux_grad_norm", "disc/disc_accuracy", "disc/disc_loss",
    "disc/sc_hidden_l2", "sc/rate", "sc/replaced", "sc/buffer_size", "sc/stored_return", "sc/new_return",
    "sc/past_stage_share", "env/progress_per_step", "episode/return", "episode/fell",
)


def stage_mean(rows: list[dict], stage: int, key: str, tail: float = 1.0) -> float:
    """Mean of `key` over the last `tail` share of `stage`'s logged iterations (1.0: all of them;
    NaN where it was never logged)."""
    vals = [r[key] for r in rows if r.get("stage") == stage and isinstance(r.get(key), (int, float))
            and math.isfinite(r[key])]
    vals = vals[len(vals) - max(1, round(len(vals) * tail)):]
    return float(np.mean(vals)) if vals else float("nan")


def unit_mean(unit_rows: list[list[dict]], stage: int, key: str, tail: float = 1.0) -> float:
    """The unit's stage mean: the mean over its run directories' metric rows of each one's stage mean."""
    return float(np.mean([stage_mean(rows, stage, key, tail) for rows in unit_rows]))


def contrast(a_units: list[list[Path]], b_units: list[list[Path]], stages, metrics, tail: float = 1.0) -> dict:
    """{stage: {metric: {a, b, diff, half_width, per_pair}}} for A - B, paired by unit position."""
    if len(a_units) != len(b_units):
        raise ValueError(f"rows have {len(a_units)} and {len(b_units)} units: they pair by position")
    a_rows = [[read_metrics(d) for d in u] for u in a_units]  # each metrics.jsonl read once
    b_rows = [[read_metrics(d) for d in u] for u in b_units]
    out = {}
    for s in stages:
        per = {}
        for k in metrics:
            a = np.array([unit_mean(u, s, k, tail) for u in a_rows])
            b = np.array([unit_mean(u, s, k, tail) for u in b_rows])
            d = a - b
            if np.isnan(d).any():
                continue
            per[k] = {"a": float(a.mean()), "b": float(b.mean()), "diff": float(d.mean()),
                      "half_width": ci95_half_width(d), "per_pair": d.tolist()}
        out[s] = per
    return out


def format_contrast(names: tuple[str, str], result: dict) -> str:
    a, b = names
    lines = []
    for s, per in result.items():
        lines.append(f"== stage {s}: {a} - {b}, stage means, paired by unit")
        for k, v in per.items():
            flag = "*" if abs(v["diff"]) > v["half_width"] else " "
            lines.append(f" {flag} {k:24s} {a} {v['a']:10.4g}  {b} {v['b']:10.4g}  diff {v['diff']:+.4g} ± "
                         f"{v['half_width']:.3g}  per pair {[round(x, 4) for x in v['per_pair']]}")
    return "\n".join(lines)


def _units(spec: str) -> tuple[str, list[list[Path]]]:
    name, dirs = spec.split("=", 1)
    return name, [[Path(p) for p in unit.split("+")] for unit in dirs.split(",")]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("rows", nargs=2, help="NAME=UNIT,UNIT,... twice (A then B); a UNIT is DIR or DIR+DIR")
    ap.add_argument("--stages", default="1,2,3")
    ap.add_argument("--metrics", default=",".join(DEFAULT_METRICS))
    ap.add_argument("--tail", type=float, default=1.0,
                    help="average the last TAIL share of each stage's iterations (1.0: the whole stage)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    (na, ua), (nb, ub) = _units(args.rows[0]), _units(args.rows[1])
    result = contrast(ua, ub, [int(s) for s in args.stages.split(",")], args.metrics.split(","), args.tail)
    print(format_contrast((na, nb), result))
    if args.out:
        args.out.write_text(json.dumps({"a": args.rows[0], "b": args.rows[1], "tail": args.tail,
                                        "contrast": result}, indent=1))
    return result


if __name__ == "__main__":
    main()
