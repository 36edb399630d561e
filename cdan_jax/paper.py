"""The CDAN paper's published numbers, in one place (everything else imports them from here).

Table 1 of the paper (Continual Ant Maze, section 4.1): per model the mean shortened distance
(SD) per maze in 2 m units, in the curriculum's order (``TABLE1_MAZES``), the "% NSD" column
(the mean over mazes of SD / start distance, x 100) and the mean episode reward.
"""

from __future__ import annotations

import dataclasses

__all__ = ["UNIT_M", "TABLE1_MAZES", "Table1Row", "TABLE1", "BASELINE_NSD_PERCENT", "CDAN_NSD_PERCENT",
           "table1_json"]

UNIT_M = 2.0  # Table 1's distance unit: 2 m (the authors' sub-cells)
TABLE1_MAZES = ("line", "corner1", "corner2", "square1", "square2", "maze1", "maze2")


@dataclasses.dataclass(frozen=True)
class Table1Row:
    """One model's row of Table 1."""

    sd_units: tuple[float, ...]  # [7] mean SD per maze of TABLE1_MAZES, 2 m units
    nsd_percent: float  # "% NSD"
    reward: float


TABLE1 = {
    "baseline": Table1Row((5.38, 5.13, 10.42, 5.83, 9.68, 2.55, 4.27), 57.87, 1.16),
    "de": Table1Row((6.16, 6.24, 9.28, 5.99, 9.55, 3.84, 3.26), 61.50, 1.44),
    "sc": Table1Row((6.03, 7.03, 11.85, 6.99, 9.85, 2.61, 4.66), 66.41, 1.57),
    "de+sc": Table1Row((6.64, 6.98, 12.04, 7.21, 10.36, 4.00, 10.74), 76.22, 1.77),
}
BASELINE_NSD_PERCENT = TABLE1["baseline"].nsd_percent
CDAN_NSD_PERCENT = TABLE1["de+sc"].nsd_percent


def table1_json() -> dict[str, dict]:
    """``{algo: {"sd_units": [7], "nsd_percent", "reward"}}``: the paper's rows as table1.json holds them."""
    return {algo: {"sd_units": list(r.sd_units), "nsd_percent": r.nsd_percent, "reward": r.reward}
            for algo, r in TABLE1.items()}
