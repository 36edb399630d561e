"""The mazes' command line: validate them and print start-to-goal distances, or draw one to a PNG.

    python -m cdan_jax.env.maze_cli check line maze1 mazes/umaze.maze [--json] [--metric euclidean]
    python -m cdan_jax.env.maze_cli check mazes/cam.curriculum
    python -m cdan_jax.env.maze_cli show maze1 --out maze1.png

Names are looked up in mazes/; .maze paths and .curriculum files (expanded) work too. A bad file
is one line ``error: ...`` on stderr and exit status 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from cdan_jax.env.distance import METRICS, distance_field, start_goal_distance
from cdan_jax.env.mazes import Maze, MazeError, load_curriculum, resolve_maze

__all__ = ["SHOW_MAX_PX", "main"]

SHOW_MAX_PX = 4000  # `show` caps the PNG's long side (Pillow refuses images beyond ~89 Mpx)


def _expand(items: Iterable[str]) -> Iterable[Maze]:
    """Mazes named on the command line: names, .maze paths, or .curriculum files (expanded)."""
    for item in items:
        if item.endswith(".curriculum"):
            yield from load_curriculum(item)
        else:
            yield resolve_maze(item)


def _cmd_check(args) -> int:
    rows = []
    for maze in _expand(args.files):
        d = start_goal_distance(maze, cell_size=args.cell_size, metric=args.metric)
        row = {"name": maze.name, "rows": maze.rows, "cols": maze.cols,
               "distance_m": d, "distance_units": d / 2.0}
        rows.append(row)
        if not args.json:
            print(f"{maze.name:<10} {maze.rows}x{maze.cols:<3} distance {d:7.3f} m "
                  f"= {d / 2:7.3f} units ({args.metric}, {args.cell_size:g} m cells)")
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


def _cmd_show(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maze = resolve_maze(args.file)
    out = Path(args.out)
    if not out.parent.is_dir():
        raise MazeError(f"--out {out}: no such directory {out.parent}")
    cell = args.cell_size
    # big mazes: the fewest distance samples per cell (3, the field's minimum) and a capped figure, so
    # the PNG stays openable
    spc = 9 if max(maze.rows, maze.cols) <= 60 else 3
    field = distance_field(maze, cell_size=cell, samples_per_cell=spc, metric=args.metric)
    d = field.at_cell(maze, maze.start)
    H, W = field.values.shape
    width_in, height_in = 1.0 + 0.8 * maze.cols, 0.6 + 0.8 * maze.rows
    scale = min(1.0, SHOW_MAX_PX / (100 * max(width_in, height_in)))
    if scale < 1.0:
        print(f"{maze.name}: {maze.rows}x{maze.cols} cells; image capped at {SHOW_MAX_PX} px on its long side "
              f"({scale * 100 * width_in:.0f}x{scale * 100 * height_in:.0f} px instead of "
              f"{100 * width_in:.0f}x{100 * height_in:.0f})")
        width_in, height_in = max(width_in * scale, 3.0), max(height_in * scale, 3.0)
    fig, ax = plt.subplots(figsize=(width_in, height_in), dpi=100)
    im = ax.imshow(field.values, origin="lower", extent=(0, W * field.spacing, 0, H * field.spacing),
                   cmap="viridis", interpolation="nearest")
    # Walls at cell resolution, flipped so row 0 is on top (origin lower).
    ax.imshow(np.ma.masked_where(~maze.walls[::-1], np.ones(maze.walls.shape)), origin="lower",
              extent=(0, maze.cols * cell, 0, maze.rows * cell), cmap="gray_r", vmin=0, vmax=1.2,
              interpolation="nearest")
    sx, sy = maze.cell_center(maze.start, cell)
    gx, gy = maze.cell_center(maze.goal, cell)
    ax.plot([sx], [sy], "o", color="blue", markersize=10, label="start")
    ax.plot([gx], [gy], "*", color="red", markersize=16, label="goal")
    ax.set_title(f"{maze.name}: {d:.2f} m ({d / 2:.2f} units, {args.metric})")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.colorbar(im, ax=ax, label="distance to goal (m)")
    fig.tight_layout()
    try:
        fig.savefig(out)
    except OSError as e:
        raise MazeError(f"--out {out}: cannot write ({e.strerror or e})") from None
    finally:
        plt.close(fig)
    print(f"wrote {args.out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m cdan_jax.env.maze_cli",
                                     description="Check and draw Continual Ant Maze layouts.")
    sub = parser.add_subparsers(dest="cmd", required=True)

    def common(p):
        p.add_argument("--cell-size", type=float, default=4.0, help="metres per cell (default 4)")
        p.add_argument("--metric", choices=METRICS, default="grid")

    p = sub.add_parser("check", allow_abbrev=False, help="validate mazes and print start-to-goal distances")
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="maze name (in mazes/), .maze path, or .curriculum file")
    p.add_argument("--json", action="store_true", help="print a JSON list instead of text")
    common(p)
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("show", allow_abbrev=False, help="draw the distance field, walls, start and goal to a PNG")
    p.add_argument("file", metavar="FILE", help="maze name (in mazes/) or .maze path")
    p.add_argument("--out", required=True, help="output PNG path")
    common(p)
    p.set_defaults(func=_cmd_show)

    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except MazeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
