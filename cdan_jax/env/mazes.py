"""Maze layouts of Continual Ant Maze: the ``.maze`` format, parsing, validation, the curriculum and
the cell-level geometry (wall rectangles, wall boxes).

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

Distance-to-goal fields are `cdan_jax.env.distance`; the command line (``check`` / ``show``) is
`cdan_jax.env.maze_cli`.
"""

from __future__ import annotations

import dataclasses
import os
from collections import deque
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = [
    "MAZES_DIR",
    "DEFAULT_CURRICULUM",
    "MazeError",
    "Maze",
    "parse_maze",
    "load_maze",
    "resolve_maze",
    "load_curriculum",
    "curriculum_file",
    "grid_distance_cells",
    "wall_rectangles",
    "wall_boxes",
]

MAZES_DIR: Path = Path(__file__).resolve().parents[2] / "mazes"  # the repository's mazes/
DEFAULT_CURRICULUM: Path = MAZES_DIR / "cam.curriculum"

WALL, FREE, START, GOAL = "#", ".", "S", "G"
_CHARS = frozenset(WALL + FREE + START + GOAL)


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


def curriculum_file(spec: str | os.PathLike) -> Path:
    """The curriculum file a config's ``curriculum`` names: ``""`` is :data:`DEFAULT_CURRICULUM`."""
    return Path(spec) if spec else DEFAULT_CURRICULUM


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
