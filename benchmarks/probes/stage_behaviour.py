"""How a stage's policy behaves, read from run directories' metrics.jsonl: no training, no JAX.

    python benchmarks/probes/stage_behaviour.py raw=DIR[,DIR...] aux=DIR[,DIR...] [--stage 1] [--last 40]

For each run directory (a vmapped run's rows are means over its seeds), over the stage's last
``--last`` iterations: episodes ended per iteration, the shares of them that fell and that reached
the goal (the rest hit the time limit), the progress reward per step in the stage's maze, the episode
return; and over the whole stage, PPO's value loss and KL. Then each row's mean over its directories.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))  # run as a script from anywhere
import argparse  # noqa: E402
import math  # noqa: E402
from pathlib import Path  # noqa: E402

from benchmarks.probes.summarize_run import read_metrics  # noqa: E402

COLUMNS = (  # (header, metric, window): window "last" = the stage's last iterations, "stage" = all of it
    ("ended/it", "episode/count", "last"),
    ("fell", "episode/fell", "last"),
    ("success", "episode/success", "last"),
    ("progress/step", "maze/{maze}/progress_per_step", "last"),
    ("return", "episode/return", "last"),
    ("value loss", "ppo/value_loss", "stage"),
    ("KL", "ppo/approx_kl", "stage"),
)


def _mean(values) -> float:
    v = [x for x in values if isinstance(x, (int, float)) and math.isfinite(x)]
    return sum(v) / len(v) if v else float("nan")


def stage_rows(run: Path, stage: int) -> list[dict]:
    """metrics.jsonl's rows of one stage (up to a line a kill cut short)."""
    rows = [r for r in read_metrics(run) if r.get("stage") == stage]
    if not rows:
        raise SystemExit(f"{run}: no metrics rows of stage {stage}")
    return rows


def behaviour(run: Path, stage: int, last: int) -> list[float]:
    rows = stage_rows(run, stage)
    maze = rows[0].get("maze", "")
    # a maze the curriculum lists twice has its curves under <name>_<stage> (runfiles.maze_curve_names)
    if not any(f"maze/{maze}/progress_per_step" in r for r in rows):
        maze = f"{maze}_{stage}"
    out = []
    for _, key, window in COLUMNS:
        use = rows[-last:] if window == "last" else rows
        out.append(_mean(r.get(key.format(maze=maze)) for r in use))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rows", nargs="+", help="NAME=DIR[,DIR...]")
    p.add_argument("--stage", type=int, default=1, help="curriculum stage, 1-based as in metrics.jsonl")
    p.add_argument("--last", type=int, default=40, help="iterations at the stage's end for the 'last' columns")
    a = p.parse_args(argv)
    head = f"{'row':10s} {'run':28s} " + " ".join(f"{h:>13s}" for h, _, _ in COLUMNS)
    print(f"stage {a.stage}; ended/it .. return: the last {a.last} iterations; value loss, KL: the whole stage")
    print(head)
    for spec in a.rows:
        name, _, dirs = spec.partition("=")
        if not dirs:
            raise SystemExit(f"row {spec!r}: expected NAME=DIR[,DIR...]")
        table = []
        for d in dirs.split(","):
            vals = behaviour(Path(d), a.stage, a.last)
            table.append(vals)
            print(f"{name:10s} {Path(d).name:28s} " + " ".join(f"{v:13.4g}" for v in vals))
        means = [_mean(col) for col in zip(*table)]
        print(f"{name:10s} {'mean':28s} " + " ".join(f"{v:13.4g}" for v in means))


if __name__ == "__main__":
    main()
