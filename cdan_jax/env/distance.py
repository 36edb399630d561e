"""Distance-to-goal fields of a maze: the three metrics, sampled on a fine grid, and their lookup.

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
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from cdan_jax.env.mazes import Maze, _bfs_cells

if TYPE_CHECKING:  # jax is imported lazily so the CLI and the fields work without paying its import
    import jax

__all__ = ["METRICS", "DistanceField", "distance_field", "lookup_distance", "start_goal_distance"]

METRICS = ("grid", "euclidean", "manhattan")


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

    def at_cell(self, maze: Maze, rc: tuple[int, int]) -> float:
        """Metres at the sample in the centre of cell ``rc`` of ``maze``, the maze this field is of."""
        return float(self.values[_cell_sample(maze, rc, self.values.shape[0] // maze.rows)])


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
    return distance_field(maze, cell_size=cell_size, samples_per_cell=samples_per_cell,
                          metric=metric).at_cell(maze, maze.start)
