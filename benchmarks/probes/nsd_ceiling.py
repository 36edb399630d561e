"""The highest NSD an episode can score in each maze, and what successful episodes scored.

    python benchmarks/probes/nsd_ceiling.py [--runs GLOB ...] [--out benchmarks/results/nsd_ceiling.json]

An episode ends on the control step the torso enters the goal cell, so a success ends about half a
cell from the goal cell's centre (the distance field's zero), not at it: its NSD is ``1 - d_end /
d_start``, under 1. Per maze of the default curriculum this writes

  border_ceiling   1 - (cell_size / 2) / d_start: a success that enters the goal cell on the
                   field's shortest way in (the grid field is 2 m there)
  successes        the evaluation episodes of the committed run directories whose final torso x-y
                   lies in the goal cell: their count and NSD (mean, min, max), from
                   ``eval/stage_<i>.npz`` (final_xy) and the env's field, as the evaluation computes it

and, over the mazes, the mean border ceiling and the mean of the per-maze success means (a policy
that succeeds in every episode scores about the latter). Merged run directories (merged_from.json)
are skipped: their episodes are their sources'.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import glob
import json
from pathlib import Path

import numpy as np

from cdan_jax.algo.evaluation import normalized_shortened_distance
from cdan_jax.env import mazes as mazes_lib
from cdan_jax.env.cam import EnvConfig, MazeTables, build_maze_tables
from cdan_jax.env.distance import lookup_distance

REPO = Path(__file__).resolve().parents[2]
DEFAULT_RUNS = ("benchmarks/results/**/eval/stage_*.npz",)


def eval_files(patterns) -> list[Path]:
    """The stage evaluation files matching ``patterns`` (relative to the repo), merged runs left out."""
    out = set()
    for pat in patterns:
        for f in glob.glob(str(REPO / pat), recursive=True):
            p = Path(f)
            if not (p.parent.parent / "merged_from.json").exists():
                out.add(p)
    return sorted(out)


def success_nsd(files, tables: MazeTables) -> dict[str, list[float]]:
    """{maze: [NSD of each evaluation episode that ended in the goal cell]} over ``files``, for the
    mazes of ``tables`` (`build_maze_tables`: the goal cells, the fields and the start distances)."""
    index = {name: i for i, name in enumerate(tables.names)}
    got: dict[str, list[float]] = {name: [] for name in tables.names}
    for f in files:
        with np.load(f) as z:
            names, final_xy = [str(n) for n in z["mazes"]], np.asarray(z["final_xy"])  # [S, mazes, N, 2]
        for j, name in enumerate(names):
            if name not in index:
                continue
            i = index[name]
            xy = final_xy[:, j].reshape(-1, 2)
            inside = np.all((xy >= tables.goal_lo[i]) & (xy <= tables.goal_hi[i]), axis=-1)
            if inside.any():
                d = np.asarray(lookup_distance(tables.field[i], tables.field_spacing, xy[inside]))
                got[name] += normalized_shortened_distance(tables.start_distance[i], d).tolist()
    return got


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", default=list(DEFAULT_RUNS), help="globs of eval/stage_<i>.npz files")
    p.add_argument("--out", default=None, help="write the JSON here (default: print it)")
    args = p.parse_args(argv)
    cfg = EnvConfig()
    tables = build_maze_tables(mazes_lib.load_curriculum(), cfg)
    files = eval_files(args.runs)
    got = success_nsd(files, tables)
    rows = {}
    for i, name in enumerate(tables.names):
        v = np.asarray(got[name])
        rows[name] = {"start_distance_m": float(tables.start_distance[i]),
                      "border_ceiling": float(1.0 - (cfg.cell_size / 2) / tables.start_distance[i]),
                      "successes": int(v.size),
                      "success_nsd_mean": float(v.mean()) if v.size else None,
                      "success_nsd_min": float(v.min()) if v.size else None,
                      "success_nsd_max": float(v.max()) if v.size else None}
    means = [r["success_nsd_mean"] for r in rows.values()]
    out = {"command": "python benchmarks/probes/nsd_ceiling.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "eval_files": len(files), "cell_size_m": cfg.cell_size, "distance_metric": cfg.distance_metric,
           "mazes": rows,
           "mean_border_ceiling": float(np.mean([r["border_ceiling"] for r in rows.values()])),
           # a maze without a success anywhere takes its border ceiling
           "mean_success_nsd": float(np.mean([m if m is not None else r["border_ceiling"]
                                              for m, r in zip(means, rows.values())])),
           "mazes_without_success": [n for n, r in rows.items() if not r["successes"]]}
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
