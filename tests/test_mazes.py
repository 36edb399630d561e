"""Tests of cdan_jax.env.mazes, .distance and .maze_cli: parsing and errors, Table 1 distances, fields, lookups,
walls, CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdan_jax.env import distance as dist
from cdan_jax.env import maze_cli
from cdan_jax.env import mazes as mz
from cdan_jax.env.distance import distance_field, lookup_distance, start_goal_distance
from cdan_jax.env.mazes import (
    DEFAULT_CURRICULUM,
    MAZES_DIR,
    Maze,
    MazeError,
    grid_distance_cells,
    load_curriculum,
    load_maze,
    parse_maze,
    resolve_maze,
    wall_boxes,
    wall_rectangles,
)

CAM_ORDER = ["line", "corner1", "corner2", "square1", "square2", "maze1", "maze2"]
TABLE1_UNITS = [8, 8, 16, 8, 12, 16, 16]  # Table 1 "distance" row, 2 m units


@pytest.fixture(scope="module")
def curriculum():
    return load_curriculum()


@pytest.fixture(scope="module")
def fields(curriculum):
    return {m.name: distance_field(m) for m in curriculum}


# ---------------------------------------------------------------------------- Table 1


def test_curriculum_order_and_table1_distances(curriculum):
    assert [m.name for m in curriculum] == CAM_ORDER
    d_m = [start_goal_distance(m) for m in curriculum]
    np.testing.assert_allclose(d_m, [2.0 * u for u in TABLE1_UNITS], atol=1e-4, rtol=0)
    np.testing.assert_allclose(np.array(d_m) / 2, TABLE1_UNITS, atol=1e-4, rtol=0)
    assert [grid_distance_cells(m) for m in curriculum] == [u // 2 for u in TABLE1_UNITS]


def test_grid_field_exact_at_every_free_cell_centre(curriculum, fields):
    # Not only the start: every free cell centre carries BFS cells x 4 m exactly.
    for m in curriculum + [resolve_maze("umaze")]:
        f = fields.get(m.name) or distance_field(m)
        for r, c in np.argwhere(~m.walls):
            xy = m.cell_center((r, c))
            i, j = int(xy[1] / f.spacing - 0.5 + 1e-9), int(xy[0] / f.spacing - 0.5 + 1e-9)
            bfs = mz._bfs_cells(m.walls, m.goal)[r, c]
            assert f.values[i, j] == pytest.approx(4.0 * bfs, abs=1e-4)
    assert start_goal_distance(resolve_maze("umaze")) == pytest.approx(24.0, abs=1e-4)


def test_manhattan_cuts_u_turns_but_grid_does_not(curriculum):
    maze2 = curriculum[6]
    assert start_goal_distance(maze2, metric="manhattan") == pytest.approx(28.0 + 4 / 9, abs=1e-3)
    assert start_goal_distance(maze2, metric="grid") == pytest.approx(32.0, abs=1e-4)


def test_euclidean_metric(curriculum):
    by = {m.name: m for m in curriculum}
    assert start_goal_distance(by["line"], metric="euclidean") == pytest.approx(16.0, abs=1e-3)
    sq = start_goal_distance(by["square1"], metric="euclidean")
    assert sq < start_goal_distance(by["square1"]) - 4
    assert sq == pytest.approx(8 * np.sqrt(2), abs=1e-3)  # free 45-degree diagonal: exact
    for m in curriculum:  # never longer than grid, never shorter than the straight line
        e = start_goal_distance(m, metric="euclidean")
        straight = np.linalg.norm(m.cell_center(m.start) - m.cell_center(m.goal))
        assert straight - 1e-4 <= e <= start_goal_distance(m) + 1e-4


@pytest.mark.parametrize("metric", ["grid", "euclidean", "manhattan"])
def test_field_properties(curriculum, metric):
    for m in curriculum:
        f = distance_field(m, metric=metric)
        spc = 9
        assert f.values.shape == (m.rows * spc, m.cols * spc) and f.values.dtype == np.float32
        assert f.spacing == pytest.approx(4.0 / spc) and f.metric == metric
        assert np.isfinite(f.values).all() and f.values.min() == 0.0
        # No local minimum but the goal: every free sample has a strictly lower free neighbour.
        free = dist._fine_free(m, spc)
        big = np.pad(np.where(free, f.values.astype(np.float64), np.inf), 1,
                     constant_values=np.inf)
        lowest_nb = np.minimum.reduce([big[:-2, 1:-1], big[2:, 1:-1], big[1:-1, :-2],
                                       big[1:-1, 2:]])
        stuck = free & ~(lowest_nb < f.values - 1e-6)
        stuck[dist._cell_sample(m, m.goal, spc)] = False
        assert not stuck.any(), (m.name, np.argwhere(stuck)[:3])


def test_field_orientation_is_bottom_up():
    # Goal in the top row as printed -> small values at high y (large i).
    m = parse_maze("#####\n#..G#\n#...#\n#S..#\n#####\n")
    f = distance_field(m)
    gx, gy = m.cell_center(m.goal)
    assert (gx, gy) == (14.0, 14.0)
    assert float(lookup_distance(f.values, f.spacing, jnp.array([gx, gy]))) == pytest.approx(0.0)
    assert f.values[-14, -14] < f.values[13, 13]


def test_samples_per_cell_must_be_odd(curriculum):
    for bad in (2, 8, 1):
        with pytest.raises(ValueError, match="odd"):
            distance_field(curriculum[0], samples_per_cell=bad)
    f3 = distance_field(curriculum[6], samples_per_cell=3)
    f11 = distance_field(curriculum[6], samples_per_cell=11)
    s = curriculum[6].cell_center(curriculum[6].start)
    for f in (f3, f11):
        assert float(lookup_distance(f.values, f.spacing, s)) == pytest.approx(32.0, abs=1e-4)


def test_cell_size_scales(curriculum):
    assert start_goal_distance(curriculum[2], cell_size=2.0) == pytest.approx(16.0, abs=1e-4)


# ---------------------------------------------------------------------------- lookup


def test_lookup_at_centres_continuity_jit_vmap(curriculum, fields):
    m = curriculum[5]  # maze1
    f = fields["maze1"]
    centres = np.array([m.cell_center(rc) for rc in map(tuple, np.argwhere(~m.walls))])
    expect = np.array([4.0 * mz._bfs_cells(m.walls, m.goal)[tuple(rc)]
                       for rc in np.argwhere(~m.walls)])
    # One jitted function for every call below (eager jnp would compile each op per shape).
    look = jax.jit(lookup_distance, static_argnums=1)
    got = look(jnp.asarray(f.values), f.spacing, jnp.asarray(centres))
    assert got.shape == (len(centres),)
    np.testing.assert_allclose(np.asarray(got), expect, atol=1e-4)

    # Midpoint of two edge-adjacent free cell centres = mean (the field is linear between them).
    a, b = m.cell_center((5, 1)), m.cell_center((5, 2))
    mid, end_a, end_b = np.asarray(look(f.values, f.spacing, np.stack([(a + b) / 2, a, b])))
    assert mid == pytest.approx((end_a + end_b) / 2, abs=1e-4)

    # Continuity in free space: tiny moves give tiny changes (slope about 1 m per m). Inside a
    # wall block between two corridors the nearest-free fill may jump; no agent gets there.
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 28, size=(4000, 2))
    r_of = m.rows - 1 - (pts[:, 1] // 4).astype(int)
    c_of = (pts[:, 0] // 4).astype(int)
    pts = pts[~m.walls[r_of, c_of]]
    assert len(pts) > 1000
    eps = 1e-3
    d0 = look(f.values, f.spacing, pts)
    d1 = look(f.values, f.spacing, pts + eps)
    assert float(jnp.max(jnp.abs(d1 - d0))) < 50 * eps

    # vmap over a batch of points gives the same as the batched call.
    vm = jax.jit(jax.vmap(lambda p: lookup_distance(f.values, f.spacing, p)))(jnp.asarray(pts))
    np.testing.assert_allclose(np.asarray(vm), np.asarray(d0), atol=1e-6)

    # Outside the grid: clamped to the edge value, still finite.
    far = look(f.values, f.spacing, jnp.array([[-100.0, -100.0], [1e3, 1e3], [-5.0, 1e3]]))
    np.testing.assert_allclose(np.asarray(far), [f.values[0, 0], f.values[-1, -1],
                                                 f.values[-1, 0]], atol=1e-6)


def test_lookup_in_the_env_field_table_with_traced_maze_id(curriculum):
    """The env's field table (`build_maze_tables`: [n_mazes, H_max, W_max], each maze padded with its
    own largest distance), indexed by a traced maze id, gives Table 1's start distances."""
    from cdan_jax.env.cam import EnvConfig, build_maze_tables

    tables = build_maze_tables(curriculum, EnvConfig())
    assert tables.field.shape == (7, 63, 63)  # line (27x63) padded up to 7x7-cell mazes

    @jax.jit
    def dist(all_fields, maze_id, xy, sp):  # field, id and spacing all traced
        return lookup_distance(all_fields[maze_id], sp, xy)

    got = jax.vmap(dist, in_axes=(None, 0, 0, None))(jnp.asarray(tables.field), jnp.arange(7),
                                                      jnp.asarray(tables.start_xy), jnp.float32(tables.field_spacing))
    np.testing.assert_allclose(np.asarray(got), [2.0 * u for u in TABLE1_UNITS], atol=1e-4)


@pytest.mark.parametrize("spc", [5, 15])
def test_start_distance_is_the_env_field_at_the_start(curriculum, spc):
    """NSD divides by `start_distance`, and the end distance is read from the env's field: both from
    the same field settings, so an ant that stays at its start scores NSD 0. The euclidean field's
    start-cell value depends on the samples per cell (the grid field's does not)."""
    import dataclasses

    from cdan_jax.env.cam import EnvConfig, build_maze_tables

    cfg = dataclasses.replace(EnvConfig(), distance_metric="euclidean", samples_per_cell=spc)
    tables = build_maze_tables(curriculum, cfg)
    at_start = jax.vmap(lookup_distance, in_axes=(0, None, 0))(
        jnp.asarray(tables.field), jnp.float32(tables.field_spacing), jnp.asarray(tables.start_xy)[:, None, :])
    np.testing.assert_allclose(np.asarray(tables.start_distance), np.asarray(at_start)[:, 0], rtol=1e-5)


# ---------------------------------------------------------------------------- walls


def test_wall_rectangles_exact_cover(curriculum):
    counts = {}
    for m in curriculum + [resolve_maze("umaze")]:
        rects = wall_rectangles(m)
        assert rects.ndim == 2 and rects.shape[1] == 4 and rects.dtype.kind == "i"
        cover = np.zeros(m.walls.shape, dtype=np.int64)
        for r0, c0, r1, c1 in rects:
            assert r0 <= r1 and c0 <= c1
            cover[r0:r1 + 1, c0:c1 + 1] += 1
        assert (cover <= 1).all(), f"{m.name}: overlapping rectangles"
        np.testing.assert_array_equal(cover == 1, m.walls)
        assert [tuple(r) for r in rects] == sorted(tuple(r) for r in rects)
        np.testing.assert_array_equal(rects, wall_rectangles(m))  # deterministic
        counts[m.name] = len(rects)
    assert counts["square2"] == 4 and counts["line"] == 4 and counts["square1"] == 4
    assert counts["maze1"] <= 6 and counts["maze2"] <= 6


def test_wall_rectangles_beats_single_scan_order():
    # Row-major greedy gives 3 strips here; the column-major cover needs only 2.
    m = Maze(name="t", walls=np.array([[1, 1, 0], [1, 1, 0], [1, 1, 1]], bool),
             start=(0, 2), goal=(1, 2))
    assert len(wall_rectangles(m)) == 2


def test_wall_boxes_world_coordinates(curriculum):
    line = curriculum[0]
    centres, half = wall_boxes(line, cell_size=4.0, wall_height=1.0)
    assert centres.shape == half.shape == (4, 3)
    rects = wall_rectangles(line)
    top = [k for k, r in enumerate(rects) if tuple(r) == (0, 0, 0, 6)][0]
    # Row 0 is the top: y in [8, 12] for a 3-row maze with 4 m cells.
    np.testing.assert_allclose(centres[top], [14.0, 10.0, 0.5])
    np.testing.assert_allclose(half[top], [14.0, 2.0, 0.5])
    # Boxes cover exactly the wall area.
    assert np.sum(np.prod(2 * half[:, :2], axis=1)) == pytest.approx(line.walls.sum() * 16.0)


# ---------------------------------------------------------------------------- Maze object


def test_cell_center_and_round_trip(curriculum):
    m = curriculum[1]  # corner1, 5x5
    np.testing.assert_allclose(m.cell_center(m.start), [6.0, 6.0])
    np.testing.assert_allclose(m.cell_center(m.goal), [14.0, 14.0])
    np.testing.assert_allclose(m.cell_center((0, 0), cell_size=2.0), [1.0, 9.0])
    again = parse_maze(m.to_text(), name=m.name)
    assert again == m and hash(again) == hash(m)
    assert (m.rows, m.cols) == (5, 5)
    assert not m.walls.flags.writeable


def test_comments_blank_lines_trailing_space():
    text = "\n; a comment\n\n#####  \n#S.G#\n; inside\n#####\n\n\n"
    m = parse_maze(text, name="tiny")
    assert (m.rows, m.cols, m.start, m.goal) == (3, 5, (1, 1), (1, 3))


# ---------------------------------------------------------------------------- errors


@pytest.mark.parametrize("text, pattern", [
    ("", r"^<string>: empty maze"),
    ("; only a comment\n\n", r"^<string>: empty maze"),
    ("#####\n#S.G#\n####\n", r"^<string>: row 2: ragged row of length 4, expected 5"),
    ("#####\n#S.G#\n\n#####\n", r"^<string>: row 2: blank line"),
    ("#####\n#SxG#\n#####\n", r"^<string>: row 1, col 2: unknown character 'x'"),
    ("#####\n#..G#\n#####\n", r"^<string>: no start 'S'"),
    ("######\n#SS.G#\n######\n",
     r"^<string>: 2 starts 'S' \(need exactly one\) at row 1 col 1, row 1 col 2$"),
    ("#####\n#S..#\n#####\n", r"^<string>: no goal 'G'"),
    ("######\n#SG.G#\n######\n", r"^<string>: 2 goals 'G' .* at row 1 col 2, row 1 col 4$"),
    ("#####\n#S.G.\n#####\n", r"^<string>: row 1, col 4: border cell is '\.'"),
    ("#.###\n#S.G#\n#####\n", r"^<string>: row 0, col 1: border cell"),
    ("#####\n#S#G#\n#####\n", r"^<string>: row 1, col 3: goal unreachable from start at row 1, col 1"),
    ("######\n#S#..#\n##.G##\n######\n", r"goal unreachable"),  # diagonal is not a move
])
def test_parse_errors(text, pattern):
    with pytest.raises(MazeError, match=pattern) as exc:
        parse_maze(text)
    assert "\n" not in str(exc.value)
    assert isinstance(exc.value, ValueError)


def test_error_from_file_names_file_row_col(tmp_path):
    p = tmp_path / "bad.maze"
    p.write_text("; header comment, not a grid row\n#####\n#S.G#\n#.?.#\n#####\n")
    with pytest.raises(MazeError) as exc:
        load_maze(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: row 2, col 2: unknown character '?'")
    with pytest.raises(MazeError, match="cannot read"):
        load_maze(tmp_path / "missing.maze")


def test_resolve_maze(tmp_path):
    assert resolve_maze("line").source == str(MAZES_DIR / "line.maze")
    assert resolve_maze(MAZES_DIR / "maze1.maze").name == "maze1"
    assert resolve_maze(str(MAZES_DIR / "umaze.maze")).name == "umaze"
    (tmp_path / "mine.maze").write_text("#####\n#S.G#\n#####\n")
    assert resolve_maze("mine", search_dir=tmp_path).rows == 3
    with pytest.raises(MazeError, match=r"nosuch: maze not found \(tried .*nosuch\.maze.*available.*line"):
        resolve_maze("nosuch")


def test_curriculum_errors(tmp_path):
    (tmp_path / "a.maze").write_text("#####\n#S.G#\n#####\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.maze").write_text("#####\n#G.S#\n#####\n")
    good = tmp_path / "ok.curriculum"
    good.write_text("; comment\n\na\nsub/b.maze\n  a  \n")
    assert [m.name for m in load_curriculum(good)] == ["a", "b", "a"]

    bad = tmp_path / "bad.curriculum"
    bad.write_text("; comment\na\n\nnope\n")
    with pytest.raises(MazeError, match=rf"^{bad}: line 4: maze 'nope' not found"):
        load_curriculum(bad)

    (tmp_path / "broken.maze").write_text("#####\n#S.G#\n####\n")
    bad2 = tmp_path / "bad2.curriculum"
    bad2.write_text("a\nbroken\n")
    with pytest.raises(MazeError) as exc:
        load_curriculum(bad2)
    assert str(exc.value).startswith(f"{bad2}: line 2: {tmp_path / 'broken.maze'}: row 2: ragged")

    empty = tmp_path / "empty.curriculum"
    empty.write_text("; nothing\n")
    with pytest.raises(MazeError, match="empty curriculum"):
        load_curriculum(empty)
    assert DEFAULT_CURRICULUM.parent == MAZES_DIR


# ---------------------------------------------------------------------------- CLI


def test_cli_check_json(capsys):
    assert maze_cli.main(["check", *CAM_ORDER, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == CAM_ORDER
    assert all(set(r) == {"name", "rows", "cols", "distance_m", "distance_units"} for r in rows)
    assert [r["distance_units"] for r in rows] == pytest.approx(TABLE1_UNITS, abs=1e-4)
    assert (rows[0]["rows"], rows[0]["cols"]) == (3, 7)


def test_cli_check_text_paths_and_curriculum(capsys):
    assert maze_cli.main(["check", str(MAZES_DIR / "umaze.maze"), str(DEFAULT_CURRICULUM),
                    "--metric", "euclidean", "--cell-size", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 8 and out[0].split()[:2] == ["umaze", "5x5"]


def test_cli_check_bad_file(tmp_path, capsys):
    bad = tmp_path / "bad.maze"
    bad.write_text("#####\n#S..#\n#####\n")
    assert maze_cli.main(["check", "line", str(bad), "maze1"]) == 1
    captured = capsys.readouterr()
    assert f"{bad}: no goal 'G'" in captured.err
    assert "Traceback" not in captured.err
    assert "maze1" not in captured.out  # stops at the first bad file


def test_cli_show_png(tmp_path, capsys):
    import matplotlib.image

    out = tmp_path / "m.png"
    assert maze_cli.main(["show", "maze2", "--out", str(out)]) == 0
    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_cli_show_caps_a_big_maze(tmp_path, capsys):
    """A maze over 300 cells long: the coarsest field (3 samples per cell) and a capped image."""
    import matplotlib.image

    big = tmp_path / "long.maze"
    big.write_text("#" * 305 + "\n#S" + "." * 301 + "G#\n" + "#" * 305 + "\n")
    out = tmp_path / "long.png"
    assert maze_cli.main(["show", str(big), "--out", str(out)]) == 0
    assert "image capped at" in capsys.readouterr().out
    assert max(matplotlib.image.imread(out).shape[:2]) <= maze_cli.SHOW_MAX_PX
