"""Maze layouts of Continual Ant Maze: parsing, validation, geometry and distance fields.

File format (``mazes/*.maze``)
------------------------------
Grid rows of single characters::

    #  wall        .  free        S  start (free)        G  goal (free)

* UTF-8 text; a leading byte-order mark is ignored. Other bytes are an error naming the file.
* Lines whose first non-blank character is ``;`` are comments and may appear anywhere; they do
  not count as grid rows. Trailing whitespace is stripped; blank lines before the first and
  after the last grid row are ignored; a blank line *between* grid rows is an error.
* Exactly one ``S`` and one ``G``; all rows the same length.
* **The border must be wall.** A non-wall border cell is an error: we do not add implied walls,
  because a silently added ring changes the layout's size (and so the world coordinates,
  distances and the wall boxes the simulator sees).
* The goal must be reachable from the start by 4-connected moves (edge-adjacent free cells).

Errors raise :class:`MazeError` (a ``ValueError``) with a one-line message
``<file>: row R, col C: <problem>`` where a position applies (0-based, counting grid rows only,
as printed) and ``<file>: <problem>`` otherwise.

Coordinate convention
---------------------
World x grows with the column, world y grows *upward*: row 0 (printed first) is at the top.
Cell ``(r, c)`` spans ``x in [c*cell, (c+1)*cell]``, ``y in [(rows-1-r)*cell, (rows-r)*cell]``;
its centre is ``((c+0.5)*cell, (rows-1-r+0.5)*cell)``. The world origin is the lower-left corner
of the (wall) border. The authors' environment uses ``cell = 4 m``.

Distance fields (:class:`DistanceField`) are stored bottom-up: ``values[i, j]`` is the sample
centred at ``x = (j+0.5)*spacing``, ``y = (i+0.5)*spacing``, so the array is flipped vertically
relative to the printed text (``values[::-1]`` looks like the file). ``H = rows*spc``,
``W = cols*spc`` for ``spc = samples_per_cell``.

Distance metrics
----------------
``grid`` (default) -- Table 1's metric: 4-connected cell-graph shortest path x cell size, exact at
every free cell centre (8, 8, 16, 8, 12, 16, 16 in 2 m units = 16, 16, 32, 16, 24, 32, 32 m with
4 m cells), continuous in between: bilinear patches over half-cells whose node values are
shared between neighbours (see ``_cell_lattice_field``). Along a straight corridor it is linear
and across it flat; elsewhere it stays within half a cell of the fine-grid Manhattan distance
except inside U-turns, where it is deliberately longer. Plain 4-connected shortest paths on the fine
samples would NOT reproduce Table 1: their Manhattan geodesics cut the inside of U-turns (maze2:
28.4 m instead of 32 m, U-maze 20.4 m instead of 24 m); that field is available as
``manhattan``. ``euclidean`` -- 8-connected Dijkstra on the fine samples (diagonal step
sqrt(2)*spacing, no corner cutting): an approximation of the straight-line shortest path, exact
along axis and 45-degree lines and at most ~8% long (octile vs straight line) in between.

All three fields have no local minimum but the goal's centre (checked in the tests). Samples
inside walls carry the value of their nearest free sample, so bilinear lookups near a wall stay
finite and continuous. Free samples unreachable from the goal (only possible in pockets cut off
from both start and goal) get the largest finite value in the field.

CLI::

    python -m cdan_jax.env.mazes check line maze1 mazes/umaze.maze [--json] [--metric euclidean]
    python -m cdan_jax.env.mazes check mazes/cam.curriculum
    python -m cdan_jax.env.mazes show maze1 --out maze1.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np

if TYPE_CHECKING:  # jax is imported lazily so the CLI and parsing work without paying its import
    import jax

__all__ = [
    "MAZES_DIR",
    "DEFAULT_CURRICULUM",
    "MazeError",
    "Maze",
    "parse_maze",
    "load_maze",
    "resolve_maze",
    "load_curriculum",
    "grid_distance_cells",
    "wall_rectangles",
    "wall_boxes",
    "DistanceField",
    "distance_field",
    "lookup_distance",
    "start_goal_distance",
    "main",
]

MAZES_DIR: Path = Path(__file__).resolve().parents[2] / "mazes"  # the repository's mazes/
DEFAULT_CURRICULUM: Path = MAZES_DIR / "cam.curriculum"

WALL, FREE, START, GOAL = "#", ".", "S", "G"
_CHARS = frozenset(WALL + FREE + START + GOAL)
METRICS = ("grid", "euclidean", "manhattan")
SHOW_MAX_PX = 4000  # `show` caps the PNG's long side (Pillow refuses images beyond ~89 Mpx)


class MazeError(ValueError):
    """A maze or curriculum file is malformed. The message is one line naming the file."""


# --------------------------------------------------------------------------------------------
# Maze
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Maze:
    """A validated maze layout.

    Attributes:
        name: file stem (e.g. ``"maze1"``).
        walls: bool ``[rows, cols]``, True = wall, in printed order (row 0 = top). Read-only.
        start: ``(row, col)`` of ``S``.
        goal: ``(row, col)`` of ``G``.
        source: file path, or ``"<string>"``.

    Equality and hashing are by content (name, walls, start, goal), so a Maze can be a dict key
    or a static argument of ``jax.jit``.
    """

    name: str
    walls: np.ndarray
    start: tuple[int, int]
    goal: tuple[int, int]
    source: str = "<string>"

    def __post_init__(self):
        # Copy and freeze the array: a frozen dataclass whose array can be mutated in place
        # would silently break the content hash.
        walls = np.array(self.walls, dtype=bool)
        if walls.ndim != 2:
            raise ValueError(f"walls must be 2-D, got shape {walls.shape}")
        walls.setflags(write=False)
        object.__setattr__(self, "walls", walls)
        object.__setattr__(self, "start", (int(self.start[0]), int(self.start[1])))
        object.__setattr__(self, "goal", (int(self.goal[0]), int(self.goal[1])))

    @property
    def rows(self) -> int:
        return int(self.walls.shape[0])

    @property
    def cols(self) -> int:
        return int(self.walls.shape[1])

    def cell_center(self, rc, cell_size: float = 4.0) -> np.ndarray:
        """World ``(x, y)`` in metres, float64 ``[2]``, of the centre of cell ``rc = (row, col)``."""
        r, c = rc
        return np.array([(c + 0.5) * cell_size, (self.rows - 1 - r + 0.5) * cell_size])

    def to_text(self) -> str:
        """The grid as printed in a ``.maze`` file (no comments), newline-terminated."""
        grid = np.where(self.walls, WALL, FREE).astype("<U1")
        grid[self.start] = START
        grid[self.goal] = GOAL
        return "".join("".join(row) + "\n" for row in grid)

    def _key(self):
        return (self.name, self.walls.shape, self.walls.tobytes(), self.start, self.goal)

    def __eq__(self, other):
        if not isinstance(other, Maze):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    def __repr__(self):
        return (f"Maze(name={self.name!r}, {self.rows}x{self.cols}, start={self.start}, "
                f"goal={self.goal}, source={self.source!r})")


def _fmt_cells(cells: Sequence[tuple[int, int]]) -> str:
    return ", ".join(f"row {r} col {c}" for r, c in cells)


def parse_maze(text: str, name: str = "maze", source: str = "<string>") -> Maze:
    """Parse and validate maze text (format in the module docstring). Raises :class:`MazeError`."""

    def fail(problem: str, rc: tuple[int, int] | None = None):
        where = f"row {rc[0]}, col {rc[1]}: " if rc is not None else ""
        raise MazeError(f"{source}: {where}{problem}")

    # Keep grid rows only (comments dropped), stripped of trailing whitespace.
    rows: list[str] = []
    for line in text.splitlines():
        line = line.rstrip()
        if line.lstrip().startswith(";"):
            continue
        rows.append(line)
    while rows and not rows[0]:
        rows.pop(0)
    while rows and not rows[-1]:
        rows.pop()
    if not rows:
        fail("empty maze (no grid rows)")

    for r, row in enumerate(rows):
        if not row:
            fail(f"row {r}: blank line inside the grid")
    width = len(rows[0])
    for r, row in enumerate(rows):
        if len(row) != width:
            fail(f"row {r}: ragged row of length {len(row)}, expected {width} (the length of row 0)")
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            if ch not in _CHARS:
                fail(f"unknown character {ch!r} (allowed: '#' wall, '.' free, 'S' start, "
                     f"'G' goal)", (r, c))

    grid = np.array([list(row) for row in rows], dtype="<U1")
    starts = [tuple(int(v) for v in p) for p in np.argwhere(grid == START)]
    goals = [tuple(int(v) for v in p) for p in np.argwhere(grid == GOAL)]
    if not starts:
        fail("no start 'S'")
    if len(starts) > 1:
        fail(f"{len(starts)} starts 'S' (need exactly one) at {_fmt_cells(starts)}")
    if not goals:
        fail("no goal 'G'")
    if len(goals) > 1:
        fail(f"{len(goals)} goals 'G' (need exactly one) at {_fmt_cells(goals)}")

    walls = grid == WALL
    n_rows, n_cols = walls.shape
    for r in range(n_rows):
        for c in range(n_cols):
            on_border = r in (0, n_rows - 1) or c in (0, n_cols - 1)
            if on_border and not walls[r, c]:
                fail(f"border cell is {rows[r][c]!r}; the border must be wall '#' "
                     f"(no implied walls)", (r, c))

    maze = Maze(name=name, walls=walls, start=starts[0], goal=goals[0], source=source)
    if _bfs_cells(walls, maze.goal)[maze.start] < 0:
        fail(f"goal unreachable from start at row {maze.start[0]}, col {maze.start[1]} "
             f"(4-connected moves between edge-adjacent free cells)", maze.goal)
    return maze


def _read_text(path: Path, what: str) -> str:
    """A UTF-8 text file (a leading byte-order mark is accepted and dropped); MazeError otherwise."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MazeError(f"{path}: cannot read {what} file ({e.strerror or e})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise MazeError(f"{path}: not a UTF-8 text {what} file (byte 0x{data[e.start]:02x} at offset "
                        f"{e.start})") from None


def load_maze(path) -> Maze:
    """Load and validate one ``.maze`` file. ``name`` is the file stem, ``source`` the path."""
    path = Path(path)
    return parse_maze(_read_text(path, "maze"), name=path.stem, source=str(path))


def _looks_like_path(s: str) -> bool:
    return "/" in s or os.sep in s or s.endswith(".maze")


def resolve_maze(name_or_path, search_dir=MAZES_DIR) -> Maze:
    """A maze by name (``"line"`` -> ``<search_dir>/line.maze``) or by path.

    Strings containing ``/`` or ending in ``.maze`` (and ``Path`` objects) are paths, relative to
    the current directory. A bare name not found in ``search_dir`` is tried as a path too.
    Unknown -> :class:`MazeError` naming every path tried and the available names.
    """
    search_dir = Path(search_dir)
    if isinstance(name_or_path, Path) or _looks_like_path(str(name_or_path)):
        tried = [Path(name_or_path)]
    else:
        tried = [search_dir / f"{name_or_path}.maze", Path(name_or_path)]
    for p in tried:
        if p.is_file():
            return load_maze(p)
    available = sorted(p.stem for p in search_dir.glob("*.maze")) if search_dir.is_dir() else []
    raise MazeError(f"{name_or_path}: maze not found (tried {', '.join(map(str, tried))}; "
                    f"available in {search_dir}: {', '.join(available) or 'none'})")


def load_curriculum(path=DEFAULT_CURRICULUM) -> list[Maze]:
    """The mazes of a ``.curriculum`` file, in file order.

    One maze per line; ``;`` comment lines and blank lines are skipped. A bare name resolves to
    ``<dir of curriculum>/<name>.maze``; an entry containing ``/`` or ending in ``.maze`` is a
    path relative to the curriculum's directory. Errors are :class:`MazeError` of the form
    ``<curriculum>: line N: <problem>`` (N 1-based, counting every line of the file); a bad maze
    file's own message is appended so both files are named.
    """
    path = Path(path)
    text = _read_text(path, "curriculum")
    base = path.parent
    mazes: list[Maze] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        entry = line.strip()
        if not entry or entry.startswith(";"):
            continue
        maze_path = base / entry if _looks_like_path(entry) else base / f"{entry}.maze"
        if not maze_path.is_file():
            raise MazeError(f"{path}: line {lineno}: maze {entry!r} not found (tried {maze_path})")
        try:
            mazes.append(load_maze(maze_path))
        except MazeError as e:
            raise MazeError(f"{path}: line {lineno}: {e}") from None
    if not mazes:
        raise MazeError(f"{path}: empty curriculum (no maze lines)")
    return mazes


# --------------------------------------------------------------------------------------------
# Cell-level geometry
# --------------------------------------------------------------------------------------------


def _bfs_cells(walls: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """4-connected BFS over free cells. Returns int ``[rows, cols]`` steps from source, -1 = unreachable."""
    dist = np.full(walls.shape, -1, dtype=np.int64)
    dist[source] = 0
    queue = deque([source])
    n_rows, n_cols = walls.shape
    while queue:
        r, c = queue.popleft()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < n_rows and 0 <= nc < n_cols and not walls[nr, nc] and dist[nr, nc] < 0:
                dist[nr, nc] = dist[r, c] + 1
                queue.append((nr, nc))
    return dist


def grid_distance_cells(maze: Maze) -> int:
    """Start-to-goal shortest path in cells, 4-connected moves (Table 1's metric, in cells)."""
    d = int(_bfs_cells(maze.walls, maze.goal)[maze.start])
    if d < 0:
        raise MazeError(f"{maze.source}: goal unreachable from start")
    return d


def _greedy_rows(walls: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Row-major scan: from each uncovered wall cell extend right, then down by full rows."""
    todo = walls.copy()
    n_rows, n_cols = walls.shape
    rects = []
    for r in range(n_rows):
        for c in range(n_cols):
            if not todo[r, c]:
                continue
            c1 = c
            while c1 + 1 < n_cols and todo[r, c1 + 1]:
                c1 += 1
            r1 = r
            while r1 + 1 < n_rows and todo[r1 + 1, c:c1 + 1].all():
                r1 += 1
            todo[r:r1 + 1, c:c1 + 1] = False
            rects.append((r, c, r1, c1))
    return rects


def _largest_rect(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Largest all-True axis-aligned rectangle (histogram/stack method), first in scan order on ties."""
    n_rows, n_cols = mask.shape
    heights = np.zeros(n_cols, dtype=np.int64)
    best, best_area = None, 0
    for r in range(n_rows):
        heights = np.where(mask[r], heights + 1, 0)
        stack: list[int] = []  # column indices with increasing heights
        for c in range(n_cols + 1):
            h = heights[c] if c < n_cols else 0
            while stack and heights[stack[-1]] >= h:
                top = stack.pop()
                left = stack[-1] + 1 if stack else 0
                area = int(heights[top]) * (c - left)
                if area > best_area:
                    best_area = area
                    best = (r - int(heights[top]) + 1, left, r, c - 1)
            stack.append(c)
    assert best is not None
    return best


def _greedy_largest(walls: np.ndarray) -> list[tuple[int, int, int, int]]:
    todo = walls.copy()
    rects = []
    while todo.any():
        r0, c0, r1, c1 = _largest_rect(todo)
        todo[r0:r1 + 1, c0:c1 + 1] = False
        rects.append((r0, c0, r1, c1))
    return rects


def wall_rectangles(maze: Maze) -> np.ndarray:
    """Cover the wall cells by disjoint axis-aligned rectangles, as few as greedy merging finds.

    MJX has no broadphase: every wall geom costs constraint rows on every physics step, so the
    number of boxes sets the simulation speed. Minimum rectangle partition is hard in general, so
    three greedy covers are computed (row-major, column-major, largest-first) and the one with the
    fewest rectangles is kept (ties: that order). A border-only room gives 4; maze1/maze2 give 6.

    Returns:
        int64 ``[K, 4]`` rows ``(r0, c0, r1, c1)``, inclusive cell indices, sorted lexicographically.
    """
    walls = maze.walls
    candidates = [
        _greedy_rows(walls),
        [(c0, r0, c1, r1) for r0, c0, r1, c1 in _greedy_rows(walls.T)],  # column-major
        _greedy_largest(walls),
    ]
    best = min(candidates, key=len)  # min keeps the first of equal lengths
    return np.array(sorted(best), dtype=np.int64).reshape(-1, 4)


def wall_boxes(maze: Maze, cell_size: float = 4.0,
               wall_height: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Wall boxes in world metres, one per :func:`wall_rectangles` row.

    Returns:
        centres float64 ``[K, 3]`` (z centre = wall_height / 2) and half-sizes float64 ``[K, 3]``
        (MuJoCo box ``size`` convention).
    """
    rects = wall_rectangles(maze).astype(np.float64)
    r0, c0, r1, c1 = rects.T
    x_lo, x_hi = c0 * cell_size, (c1 + 1) * cell_size
    y_lo, y_hi = (maze.rows - 1 - r1) * cell_size, (maze.rows - r0) * cell_size  # row 0 on top
    z = np.full_like(x_lo, wall_height / 2)
    centres = np.stack([(x_lo + x_hi) / 2, (y_lo + y_hi) / 2, z], axis=-1)
    half = np.stack([(x_hi - x_lo) / 2, (y_hi - y_lo) / 2, z], axis=-1)
    return centres, half


# --------------------------------------------------------------------------------------------
# Distance fields
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class DistanceField:
    """Geodesic distance to the goal sampled on a fine grid.

    Attributes:
        values: float32 ``[H, W]`` metres to the goal; ``values[i, j]`` is the sample centred at
            ``x = (j+0.5)*spacing``, ``y = (i+0.5)*spacing`` (bottom-up, flipped vs the text).
        spacing: metres between samples, ``cell_size / samples_per_cell``.
        metric: ``"grid"`` or ``"euclidean"``.
    """

    values: np.ndarray
    spacing: float
    metric: str

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.values.shape)


def _fine_free(maze: Maze, spc: int) -> np.ndarray:
    """bool ``[H, W]`` free mask of the fine grid, bottom-up (row i=0 is y=0)."""
    return np.kron(~maze.walls[::-1], np.ones((spc, spc), dtype=bool)).astype(bool)


def _cell_sample(maze: Maze, rc: tuple[int, int], spc: int) -> tuple[int, int]:
    """(i, j) of the fine sample at the centre of cell rc (spc odd -> exact centre)."""
    r, c = rc
    return (maze.rows - 1 - r) * spc + spc // 2, c * spc + spc // 2


def _check_spc(samples_per_cell: int) -> int:
    spc = int(samples_per_cell)
    if spc != samples_per_cell or spc < 3 or spc % 2 == 0:
        # Odd so that a cell centre is a sample centre (exact Table-1 distances at cell centres).
        raise ValueError(f"samples_per_cell must be an odd integer >= 3, got {samples_per_cell!r}")
    return spc


def _cell_lattice_field(maze: Maze, spc: int) -> np.ndarray:
    """The ``grid`` metric in cells, sampled at fine sample centres; float64 ``[H, W]``, printed order.

    Each free cell is split into four half-cell quadrants; each quadrant is the bilinear patch of
    four node values (units: cells of path length):

    * cell centre: ``D`` = 4-connected BFS distance from the goal cell (exact: Table 1);
    * edge midpoint towards a free neighbour ``n``: ``(D + D_n) / 2`` (they differ by exactly 1:
      a grid graph is bipartite), shared by both cells;
    * edge midpoint towards a wall: ``D + 1/2`` if this is the goal cell, or if the opposite
      neighbour is downhill (keep climbing away from the exit, as the Manhattan distance does in
      dead ends and bends); else ``D`` (flat across a corridor);
    * cell corner: mean, over the free cells around the corner that are edge-connected to this
      one around it, of each cell's Manhattan estimate ``D + (Mx - D) + (My - D)`` from its two
      midpoints next to the corner (diagonal pinches keep their own value: they touch at a point).

    Every node value is shared by all patches that meet there, so the field is continuous and
    exact at cell centres; in a straight corridor it is linear along and flat across.
    """
    walls = np.pad(maze.walls, 1, constant_values=True)  # guard ring so c+d is always in range
    free = ~walls
    goal = (maze.goal[0] + 1, maze.goal[1] + 1)
    d_cells = _bfs_cells(walls, goal).astype(np.float64)
    reached = d_cells >= 0
    # Pocket cells cut off from the goal: as far as the farthest reachable cell (flat pocket).
    d_cells = np.where(free & ~reached, d_cells[reached].max(), d_cells)
    d_cells[walls] = np.nan
    R, C = walls.shape

    def shift(a, dr, dc, fill):
        """out[r, c] = a[r+dr, c+dc] (fill outside)."""
        out = np.full_like(a, fill)
        rs, rd = (slice(dr, None), slice(None, R - dr)) if dr >= 0 else (slice(None, dr), slice(-dr, None))
        cs, cd = (slice(dc, None), slice(None, C - dc)) if dc >= 0 else (slice(None, dc), slice(-dc, None))
        out[rd, cd] = a[rs, cs]
        return out

    is_goal = np.zeros_like(walls)
    is_goal[goal] = True
    dirs = {(-1, 0), (1, 0), (0, -1), (0, 1)}
    mid = {}
    for dr, dc in dirs:
        n_free = shift(free, dr, dc, False)
        n_d = shift(d_cells, dr, dc, np.nan)
        opp_free = shift(free, -dr, -dc, False)
        opp_d = shift(d_cells, -dr, -dc, np.nan)
        climb = is_goal | (opp_free & (opp_d == d_cells - 1))
        mid[dr, dc] = np.where(n_free, (d_cells + n_d) / 2, np.where(climb, d_cells + 0.5, d_cells))

    corner = {}
    for sr in (-1, 1):
        for sc in (-1, 1):
            def estimate(er, ec):
                """Manhattan estimate of corner (sr, sc) of cell c by the cell at c+(er, ec)."""
                dr_, dc_ = sr - 2 * er, sc - 2 * ec  # that cell sees the same corner in direction
                est = mid[dr_ // abs(dr_), 0] + mid[0, dc_ // abs(dc_)] - d_cells
                return shift(est, er, ec, np.nan)
            f_v = shift(free, sr, 0, False)
            f_h = shift(free, 0, sc, False)
            f_d = shift(free, sr, sc, False) & (f_v | f_h)
            total = estimate(0, 0).copy()
            count = np.ones_like(total)
            for flag, (er, ec) in ((f_v, (sr, 0)), (f_h, (0, sc)), (f_d, (sr, sc))):
                total += np.where(flag, np.nan_to_num(estimate(er, ec)), 0.0)
                count += flag
            corner[sr, sc] = total / count

    # Fine samples: cell index and offset from the cell centre in cells (oy positive = down).
    H, W = maze.rows * spc, maze.cols * spc
    I, J = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    r, c = I // spc + 1, J // spc + 1  # +1: guard ring
    oy = ((I % spc) + 0.5) / spc - 0.5
    ox = ((J % spc) + 0.5) / spc - 0.5
    down, right = oy >= 0, ox >= 0
    m_row = np.where(down, mid[1, 0][r, c], mid[-1, 0][r, c])
    m_col = np.where(right, mid[0, 1][r, c], mid[0, -1][r, c])
    k = np.select([down & right, down & ~right, ~down & right],
                  [corner[1, 1][r, c], corner[1, -1][r, c], corner[-1, 1][r, c]],
                  corner[-1, -1][r, c])
    u, v = 2 * np.abs(ox), 2 * np.abs(oy)
    d = d_cells[r, c]
    return d * (1 - u) * (1 - v) + m_col * u * (1 - v) + m_row * (1 - u) * v + k * u * v


def _fine_dijkstra(free: np.ndarray, source: tuple[int, int], diagonal: bool) -> np.ndarray:
    """Shortest paths in samples from ``source`` over free samples; float64 ``[H, W]``, inf = unreached."""
    from scipy import sparse
    from scipy.sparse import csgraph

    H, W = free.shape
    idx = np.arange(H * W).reshape(H, W)
    src, dst, wgt = [], [], []

    def add(ok, a_idx, b_idx, w):
        src.append(a_idx[ok])
        dst.append(b_idx[ok])
        wgt.append(np.full(int(ok.sum()), w))

    add(free[:, :-1] & free[:, 1:], idx[:, :-1], idx[:, 1:], 1.0)  # x neighbours
    add(free[:-1, :] & free[1:, :], idx[:-1, :], idx[1:, :], 1.0)  # y neighbours
    if diagonal:
        # Diagonals only if both edge-adjacent samples are free, so paths never cut wall corners.
        both = free[:-1, 1:] & free[1:, :-1]
        add(both & free[:-1, :-1] & free[1:, 1:], idx[:-1, :-1], idx[1:, 1:], np.sqrt(2.0))
        add(both & free[:-1, :-1] & free[1:, 1:], idx[:-1, 1:], idx[1:, :-1], np.sqrt(2.0))
    graph = sparse.coo_matrix(
        (np.concatenate(wgt), (np.concatenate(src), np.concatenate(dst))), shape=(H * W, H * W)
    ).tocsr()
    return csgraph.dijkstra(graph, directed=False, indices=int(idx[source])).reshape(H, W)


def distance_field(maze: Maze, cell_size: float = 4.0, samples_per_cell: int = 9,
                   metric: str = "grid") -> DistanceField:
    """Distance to the goal's cell centre at every fine sample (conventions: module docstring).

    A sample is free iff its cell is free.

    * ``grid``: exact cell-graph distance (4-connected BFS x cell size) on the skeleton of
      cell centres, continuous bilinear half-cell patches elsewhere (:func:`_cell_lattice_field`).
      Why not plain 4-connected Dijkstra on the fine samples: its Manhattan geodesics cut the
      inside of U-turns (maze2 would be 28.4 m, not Table 1's 32 m; the U-maze 20.4 m, not 24 m).
      Across a corridor the field is flat, so it never penalises being off the centre line.
    * ``manhattan``: that plain 4-connected fine-grid Dijkstra (true L1 geodesic up to sampling).
    * ``euclidean``: 8-connected fine-grid Dijkstra, diagonal sqrt(2) steps without corner
      cutting; approximates the straight-line geodesic (exact on axis and 45-degree lines, at
      most ~8% long in between).

    Path lengths are computed in samples and scaled by the spacing at the end (float64), so
    cell-centre values are exact multiples of the cell size before the float32 cast.

    Returns:
        :class:`DistanceField` with float32 values ``[rows*spc, cols*spc]``, bottom-up.
    """
    from scipy import ndimage

    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    spc = _check_spc(samples_per_cell)
    spacing = float(cell_size) / spc
    free = _fine_free(maze, spc)

    if metric == "grid":
        # Cells -> samples, bottom-up like every field.
        steps = _cell_lattice_field(maze, spc)[::-1] * spc
    else:
        steps = _fine_dijkstra(free, _cell_sample(maze, maze.goal, spc),
                               diagonal=(metric == "euclidean"))
        finite = np.isfinite(steps) & free
        # Free pockets disconnected from the goal: the largest finite value (bounded and "far").
        steps[free & ~finite] = steps[finite].max()
    dist = np.where(free, steps, 0.0) * spacing

    # Wall samples copy their nearest free sample, keeping bilinear lookups finite and continuous.
    _, (ni, nj) = ndimage.distance_transform_edt(~free, return_indices=True)
    values = dist[ni, nj].astype(np.float32)
    values.setflags(write=False)
    return DistanceField(values=values, spacing=spacing, metric=metric)


def lookup_distance(values, spacing, xy) -> "jax.Array":
    """Bilinear interpolation of a distance field at world points (pure jnp; jit/vmap friendly).

    Args:
        values: ``[H, W]`` field (numpy or traced jax array), ``values[i, j]`` at
            ``((j+0.5)*spacing, (i+0.5)*spacing)``.
        spacing: metres between samples (python float or traced scalar).
        xy: ``[..., 2]`` world (x, y) in metres.

    Returns:
        ``[...]`` interpolated distances (float32 for float32 inputs). Points outside the sample
        grid are clamped to its edge. The env stacks its mazes' fields into one padded table
        (`cdan_jax.env.cam.build_maze_tables`) and passes the traced maze's row.
    """
    import jax.numpy as jnp

    values = jnp.asarray(values)
    xy = jnp.asarray(xy, dtype=values.dtype)
    H, W = values.shape
    u = jnp.clip(xy[..., 0] / spacing - 0.5, 0.0, W - 1.0)
    v = jnp.clip(xy[..., 1] / spacing - 0.5, 0.0, H - 1.0)
    # Lower corner clipped to H-2 / W-2 so the upper neighbour is in range; at u = W-1 the
    # weight fu is then 1 and the result is exactly the last column.
    j0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, max(W - 2, 0))
    i0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, max(H - 2, 0))
    j1 = jnp.minimum(j0 + 1, W - 1)
    i1 = jnp.minimum(i0 + 1, H - 1)
    fu = u - j0
    fv = v - i0
    v00 = values[i0, j0]
    v01 = values[i0, j1]
    v10 = values[i1, j0]
    v11 = values[i1, j1]
    return (v00 * (1 - fu) + v01 * fu) * (1 - fv) + (v10 * (1 - fu) + v11 * fu) * fv


def start_goal_distance(maze: Maze, cell_size: float = 4.0, metric: str = "grid",
                        samples_per_cell: int = 9) -> float:
    """Start-to-goal distance in metres, read from the field at the start cell's centre sample."""
    spc = _check_spc(samples_per_cell)
    field = distance_field(maze, cell_size=cell_size, samples_per_cell=spc, metric=metric)
    return float(field.values[_cell_sample(maze, maze.start, spc)])


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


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
    # big mazes: fewer distance samples per cell and a capped figure, so the PNG stays openable
    spc = 9 if max(maze.rows, maze.cols) <= 60 else 3 if max(maze.rows, maze.cols) <= 300 else 1
    field = distance_field(maze, cell_size=cell, samples_per_cell=spc, metric=args.metric)
    d = float(field.values[_cell_sample(maze, maze.start, spc)])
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
    parser = argparse.ArgumentParser(prog="python -m cdan_jax.env.mazes",
                                     description="Check and draw Continual Ant Maze layouts.")
    sub = parser.add_subparsers(dest="cmd", required=True)

    def common(p):
        p.add_argument("--cell-size", type=float, default=4.0, help="metres per cell (default 4)")
        p.add_argument("--metric", choices=METRICS, default="grid")

    p = sub.add_parser("check", help="validate mazes and print start-to-goal distances")
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="maze name (in mazes/), .maze path, or .curriculum file")
    p.add_argument("--json", action="store_true", help="print a JSON list instead of text")
    common(p)
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("show", help="draw the distance field, walls, start and goal to a PNG")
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
