"""benchmarks/probes/nsd_ceiling.py on a hand-made eval file: the NSD of the episodes that end in the goal cell."""

import numpy as np

from benchmarks.probes.nsd_ceiling import eval_files, success_nsd
from cdan_jax.env import mazes as mazes_lib
from cdan_jax.env.cam import EnvConfig, build_maze_tables


def test_success_nsd_by_hand(tmp_path):
    line, corner1 = mazes_lib.resolve_maze("line"), mazes_lib.resolve_maze("corner1")
    goal = line.cell_center(line.goal)  # line runs along +x, its start 16 m from the goal's centre
    # seed 0, line: at the goal's centre (NSD 1), on the goal cell's near border (2 m: 0.875), and one
    # episode short of the goal cell (not a success); corner1's episodes all end at its start
    final_xy = np.zeros((1, 2, 3, 2), np.float32)
    final_xy[0, 0] = [goal, goal - [1.99, 0.0], goal - [2.5, 0.0]]
    final_xy[0, 1] = corner1.cell_center(corner1.start)
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    np.savez(run / "eval" / "stage_1.npz", mazes=np.array(["line", "corner1"]), final_xy=final_xy)
    merged = tmp_path / "merged"
    (merged / "eval").mkdir(parents=True)
    np.savez(merged / "eval" / "stage_1.npz", mazes=np.array(["line", "corner1"]), final_xy=final_xy)
    (merged / "merged_from.json").write_text("[]")
    files = eval_files([str(tmp_path / "*" / "eval" / "stage_*.npz")])
    assert files == [run / "eval" / "stage_1.npz"]  # a merged run's episodes are its sources'
    got = success_nsd(files, build_maze_tables([line, corner1], EnvConfig()))
    np.testing.assert_allclose(got["line"], [1.0, 1 - 1.99 / 16], atol=1e-4)
    assert got["corner1"] == []
