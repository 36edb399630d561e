"""Figures and a Markdown report for a finished (or partly finished) run directory.

    python -m cdan_jax.report RUN_DIR [--out DIR] [--video]
    python -m cdan_jax.report --table1 runs/table1            # the four models of Table 1
    python -m cdan_jax.report RUN_DIR --table1 runs/table1    # both in one report.md

Writes into RUN_DIR (or ``--out DIR``) PNG figures and ``report.md`` that shows them
with relative links:

  trajectories_final.png     every maze top-down (walls, start, goal cell), the final
                             policy's evaluation trajectories (seed 0), one panel per maze
  trajectories_stage_<i>.png the same after stage i for the mazes trained so far (1..i);
                             stages count from 1 as in the console and eval/stage_<i>.npz
  diversity.png              trajectories relative to their start, coloured by context
                             (maze id); from ``eval/diversity.npz`` when the trainer wrote
                             one, else the final maze evaluations
  curves.png                 training curves vs env steps with stage boundaries: return,
                             policy entropy, discriminator accuracy, self-correction rate,
                             steps/s, learning rate (all from metrics.jsonl; runs written
                             before steps/s was logged there show that panel empty)
  nsd_matrix.png             NSD[after stage i, maze] heat map in percent
  table1.png                 (--table1) % NSD per model with the seed spread, per-maze SD
  video_<maze>.gif           (--video) the final policy in each maze, MuJoCo offscreen
                             renderer (MUJOCO_GL, default egl); skipped with one line when
                             no GL backend works

A run directory lacking a piece the report needs (config.json, eval/stage_*.npz) is an
error naming it (exit code 2, no traceback); a run with only some stages done still gets
figures for those stages.

Conventions (cdan_jax.mazes): world x = column, y up, row 0 at the top; 4 m cells (the
EnvConfig default; config.json has no cell size).
"""

from __future__ import annotations

import os

# mujoco picks its GL backend when it is first imported; the report is usually the first
# to import it (only the video path does). egl works on GPU hosts and on Mesa CPU hosts.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import dataclasses
import json
import math
import re
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from cdan_jax import mazes as mazes_lib
from cdan_jax import paper, runfiles
from cdan_jax.runfiles import EPISODE_KEYS, STEPS_PER_SECOND

__all__ = ["ReportError", "RunData", "load_run", "make_report", "main", "DPI", "CELL_SIZE"]

DPI = 100
CELL_SIZE = 4.0  # metres per maze cell: EnvConfig's default (not stored in config.json)
UNIT_M = paper.UNIT_M  # Table 1's distance unit
# Figure sizes in inches. Every size is a multiple of 1/4 inch so that size x DPI is an
# exact integer number of pixels (the tests check the PNGs' pixel sizes).
PANEL_IN = 3.5
TITLE_IN = 0.75
CURVES_FIGSIZE = (15.0, 8.0)
DIVERSITY_FIGSIZE = (7.0, 7.0)
TABLE1_FIGSIZE = (16.0, 6.0)
CURVE_PANELS = (  # (metrics key(s), title, y-axis label); the first key present is drawn
    (("episode/return",), "episode return (training envs)", "return per finished episode"),
    (("ppo/entropy",), "policy entropy", "entropy (nats)"),
    (("disc/disc_accuracy",), "discriminator accuracy", "accuracy (fraction)"),
    (("sc/rate", "disc/sc_rate"), "self-correction rate", "fraction of replayed windows"),
    ((STEPS_PER_SECOND,), "env steps / s", "env steps / s (one point per compiled call)"),
    (("train/learning_rate",), "learning rate", "learning rate"),
)
ALGO_ORDER = ("baseline", "de", "sc", "de+sc")


class ReportError(ValueError):
    """A run (or Table 1) directory lacks something the report needs; one line naming it."""


def traj_figsize(n_panels: int) -> tuple[float, float]:
    """(width, height) inches of a trajectory figure with ``n_panels`` maze panels (at least two
    panels wide, so that the title of a one-panel figure fits)."""
    ncols = min(max(n_panels, 1), 4)
    nrows = math.ceil(max(n_panels, 1) / ncols)
    return PANEL_IN * max(ncols, 2), PANEL_IN * nrows + TITLE_IN


def nsd_figsize(n_stages: int, n_mazes: int) -> tuple[float, float]:
    """(width, height) inches of the NSD heat map (one extra column: the average)."""
    return 2.5 + 1.25 * (n_mazes + 1), 1.5 + 0.5 * max(n_stages, 1)


def _figure(figsize):
    # A bare Figure (no pyplot): no global state, no GUI backend; savefig picks Agg for PNG.
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=DPI)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, format="png")
    return path


# ---------------------------------------------------------------------------------- loading
@dataclasses.dataclass
class RunData:
    """What the report reads from one run directory."""

    run_dir: Path
    config: dict
    maze_names: list[str]
    mazes: list[mazes_lib.Maze]
    stages: list[tuple[int, dict]]  # (0-based stage index, arrays of eval/stage_<i>.npz), sorted
    metrics: list[dict]
    results: dict | None
    results_md: str | None
    diversity: dict | None  # arrays of eval/diversity.npz, if present
    notes: list[str]
    cell_size: float = CELL_SIZE

    @property
    def algo(self) -> str:
        return str(self.config.get("algo", "?"))

    @property
    def seeds(self) -> list:
        return list(self.config.get("seeds", [0]))

    @property
    def final(self) -> tuple[int, dict]:
        return self.stages[-1]

    def nsd_matrix(self) -> np.ndarray:
        """NSD[stage row, maze] (fractions, mean over seeds): results.json, else the npz files."""
        if self.results and self.results.get("nsd_matrix"):
            m = np.array([[np.nan if v is None else float(v) for v in row]
                          for row in self.results["nsd_matrix"]], dtype=float)
            if m.ndim == 2 and m.shape[1] == len(self.maze_names):
                return m
        return np.stack([np.asarray(ev["nsd"], float).mean(axis=0) for _, ev in self.stages])


EVAL_KEYS = ("nsd", "success_rate", "trajectories", "final_xy")


def _load_npz(path: Path, required: Sequence[str]) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # truncated file of a killed run, not an npz, ...
        raise ReportError(f"cannot read {path} ({type(e).__name__}: {e})") from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ReportError(f"{path} lacks the array(s) {', '.join(missing)}")
    return arrays


def _resolve_mazes(names: Sequence[str], config: dict, run_dir: Path) -> list[mazes_lib.Maze]:
    """The Maze of each evaluated name: from the run's curriculum, else by name in mazes/."""
    by_name: dict[str, mazes_lib.Maze] = {}
    cur = config.get("curriculum") or ""
    cur_path = Path(cur) if cur else mazes_lib.DEFAULT_CURRICULUM
    candidates = [cur_path] if cur_path.is_absolute() else [cur_path, run_dir / cur_path]
    for p in candidates:
        if p.is_file():
            try:
                by_name = {m.name: m for m in mazes_lib.load_curriculum(p)}
                break
            except mazes_lib.MazeError:
                pass
    out = []
    for n in names:
        if n in by_name:
            out.append(by_name[n])
            continue
        try:
            out.append(mazes_lib.resolve_maze(n))
        except mazes_lib.MazeError:
            raise ReportError(f"maze {n!r} of {run_dir} is neither in its curriculum ({cur or 'default'}) "
                              f"nor in {mazes_lib.MAZES_DIR}") from None
    return out


def _read_metrics(path: Path, notes: list[str]) -> list[dict]:
    rows, bad = [], 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)  # json accepts NaN / Infinity
        except json.JSONDecodeError:
            bad += 1  # e.g. the half-written last line of a killed run
            continue
        if isinstance(row, dict):
            rows.append(row)
    if bad:
        notes.append(f"metrics.jsonl: skipped {bad} unreadable line(s)")
    return rows


def _stage_files(eval_dir: Path) -> list[tuple[int, Path]]:
    """(0-based stage index, path) of eval/stage_<i>.npz, sorted. Files count stages from 1; run
    directories written before that counted from 0 (they have a stage_0.npz)."""
    found = []
    for p in eval_dir.glob("stage_*.npz"):
        m = re.fullmatch(r"stage_(\d+)\.npz", p.name)
        if m:
            found.append((int(m.group(1)), p))
    offset = 0 if any(i == 0 for i, _ in found) else 1
    return sorted((i - offset, p) for i, p in found)


def load_run(run_dir) -> RunData:
    """Reads a run directory; raises ReportError naming what is missing."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"run directory {run_dir} does not exist")
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise ReportError(f"{run_dir} has no config.json (not a run directory)")
    try:
        config = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{cfg_path} is not valid JSON ({e})") from None
    stage_files = _stage_files(run_dir / "eval")
    if not stage_files:
        raise ReportError(f"{run_dir} has no eval/stage_*.npz (run not finished a stage?)")
    notes: list[str] = []
    stages = [(i, _load_npz(p, EVAL_KEYS)) for i, p in stage_files]
    last = stages[-1][1]
    n_mazes = last["nsd"].shape[-1]
    if "mazes" in last:
        names = [str(n) for n in last["mazes"].tolist()]
    else:
        names = []
    if len(names) != n_mazes:
        raise ReportError(f"{stage_files[-1][1]} has no maze names for its {n_mazes} mazes (array 'mazes')")
    for i, ev in stages:
        if ev["nsd"].shape[-1] != n_mazes:
            raise ReportError(f"{dict(stage_files)[i]} has {ev['nsd'].shape[-1]} mazes, "
                              f"the last stage {n_mazes}")
    mazes = _resolve_mazes(names, config, run_dir)
    metrics = []
    if (run_dir / "metrics.jsonl").is_file():
        metrics = _read_metrics(run_dir / "metrics.jsonl", notes)
    else:
        notes.append("no metrics.jsonl: the training curves are empty")
    results = results_md = None
    if (run_dir / "results.json").is_file():
        try:
            results = json.loads((run_dir / "results.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ReportError(f"{run_dir / 'results.json'} is not valid JSON ({e}); the run's last stage "
                              f"end rewrites it (train.py --resume {run_dir}), or delete it to report from "
                              f"eval/stage_*.npz") from None
    else:
        notes.append("no results.json: numbers are taken from eval/stage_*.npz")
    if (run_dir / "results.md").is_file():
        results_md = (run_dir / "results.md").read_text()
    diversity = None
    if (run_dir / "eval" / "diversity.npz").is_file():
        try:
            diversity = _load_npz(run_dir / "eval" / "diversity.npz", ("trajectories",))
        except ReportError as e:
            notes.append(f"{e}; the diversity plot uses the maze evaluations")
    done = [i for i, _ in stages]
    if done != list(range(n_mazes)):
        notes.append(f"partial run: evaluations after stage(s) {', '.join(str(i + 1) for i in done)} of "
                     f"{n_mazes}; figures show what exists")
    cell = float(config.get("cell_size", CELL_SIZE))
    return RunData(run_dir=run_dir, config=config, maze_names=names, mazes=mazes, stages=stages,
                   metrics=metrics, results=results, results_md=results_md, diversity=diversity,
                   notes=notes, cell_size=cell)


# ---------------------------------------------------------------------------------- mazes
def draw_maze(ax, maze: mazes_lib.Maze, cell: float = CELL_SIZE) -> None:
    """Top-down maze: walls as filled rectangles, goal cell shaded, start dot, goal star."""
    from matplotlib.patches import Rectangle

    rows, cols = maze.rows, maze.cols
    ax.add_patch(Rectangle((0, 0), cols * cell, rows * cell, facecolor="white", edgecolor="none", zorder=0))
    for r0, c0, r1, c1 in mazes_lib.wall_rectangles(maze):
        ax.add_patch(Rectangle((c0 * cell, (rows - 1 - r1) * cell), (c1 - c0 + 1) * cell, (r1 - r0 + 1) * cell,
                               facecolor="0.35", edgecolor="0.25", linewidth=0.5, zorder=1))
    g = maze.cell_center(maze.goal, cell)
    s = maze.cell_center(maze.start, cell)
    ax.add_patch(Rectangle((g[0] - cell / 2, g[1] - cell / 2), cell, cell, facecolor="tab:red", alpha=0.18,
                           edgecolor="none", zorder=1))
    ax.plot([s[0]], [s[1]], "o", color="blue", markersize=7, zorder=5, label="start")
    ax.plot([g[0]], [g[1]], "*", color="red", markersize=13, markeredgecolor="darkred", zorder=5, label="goal")
    ax.set_xlim(0, cols * cell)
    ax.set_ylim(0, rows * cell)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks(np.arange(0, cols * cell + 1e-9, cell))
    ax.set_yticks(np.arange(0, rows * cell + 1e-9, cell))
    ax.tick_params(labelsize=6, length=2)


def _trajectory_figure(run: RunData, ev: dict, maze_ids: Sequence[int], title: str, path: Path) -> Path:
    """One panel per maze id: the maze and ev's N trajectories of seed 0."""
    from matplotlib import colormaps

    import textwrap

    n = len(maze_ids)
    fig = _figure(traj_figsize(n))
    ncols = min(max(n, 1), 4)
    nrows = math.ceil(max(n, 1) / ncols)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    traj = np.asarray(ev["trajectories"], float)  # [S, n_mazes, N, T, 2]
    final_xy = np.asarray(ev["final_xy"], float)  # [S, n_mazes, N, 2]
    cmap = colormaps["viridis"]
    for ax, m in zip(axes, maze_ids):
        maze = run.mazes[m]
        draw_maze(ax, maze, run.cell_size)
        n_eps = traj.shape[2]
        for e in range(n_eps):
            colour = cmap(e / max(n_eps - 1, 1))
            xy = traj[0, m, e]
            ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, linewidth=1.0, alpha=0.75, zorder=3)
            ax.plot([final_xy[0, m, e, 0]], [final_xy[0, m, e, 1]], "o", color=colour, markersize=3,
                    markeredgecolor="black", markeredgewidth=0.4, zorder=4)
        nsd = 100 * float(np.asarray(ev["nsd"])[0, m])
        sr = 100 * float(np.asarray(ev["success_rate"])[0, m])
        ax.set_title(f"{maze.name}: NSD {nsd:.0f}%, success {sr:.0f}%", fontsize=9)
    for ax in axes[n:]:
        ax.set_axis_off()
    # wrapped to the figure's width (about 14 characters per inch at 10 pt), so a one-panel figure keeps it
    fig.suptitle(textwrap.fill(title, width=int(fig.get_figwidth() * 14)), fontsize=10)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.06, top=1 - TITLE_IN / fig.get_figheight() * 0.9,
                        wspace=0.25, hspace=0.35)
    return _save(fig, path)


def plot_trajectories(run: RunData, out: Path) -> list[Path]:
    """trajectories_final.png (all mazes) and trajectories_stage_<i>.png (i = 1, 2, ...: mazes 1..i)."""
    n = len(run.maze_names)
    seed = run.seeds[0] if run.seeds else 0
    stage, ev = run.final
    n_eps = np.asarray(ev["trajectories"]).shape[2]
    paths = [_trajectory_figure(
        run, ev, range(n),
        f"{run.algo}: final policy (after stage {stage + 1}, {run.maze_names[min(stage, n - 1)]}), "
        f"seed {seed}, {n_eps} evaluation episodes per maze", out / "trajectories_final.png")]
    for i, ev_i in run.stages:
        ids = range(min(i, n - 1) + 1)
        paths.append(_trajectory_figure(
            run, ev_i, ids, f"{run.algo}: after stage {i + 1} (trained on {run.maze_names[min(i, n - 1)]}), "
            f"seed {seed}, mazes seen so far", out / f"trajectories_stage_{i + 1}.png"))
    return paths


# ---------------------------------------------------------------------------------- diversity
def plot_diversity(run: RunData, out: Path) -> tuple[Path, str]:
    """diversity.png; returns (path, the sentence the report prints about its source)."""
    from matplotlib import colormaps
    from matplotlib.lines import Line2D

    if run.diversity is not None:
        traj = np.asarray(run.diversity["trajectories"], float)  # [S, n_ctx, N, T, 2]
        labels = run.diversity.get("labels")
        labels = ([str(x) for x in np.asarray(labels).tolist()] if labels is not None
                  else [f"context {c}" for c in range(traj.shape[1])])
        if len(labels) != traj.shape[1]:
            labels = [f"context {c}" for c in range(traj.shape[1])]
        source = ("Trajectories of the final policy rolled out in an empty square "
                  "(`eval/diversity.npz`), one colour per context, drawn relative to the start.")
        title = f"{run.algo}: empty-square rollouts by context (seed {run.seeds[0] if run.seeds else 0})"
    else:
        traj = np.asarray(run.final[1]["trajectories"], float)
        labels = [f"{m} ({i})" for i, m in enumerate(run.maze_names)]
        source = ("This plot uses the final maze evaluations (one context = one maze's one-hot part), "
                  "not an empty-square rollout as in the paper: each maze's trajectories are drawn "
                  "relative to their start point, so the walls shape them too.")
        title = f"{run.algo}: final-eval trajectories by context (maze id), relative to the start"
    fig = _figure(DIVERSITY_FIGSIZE)
    ax = fig.subplots()
    cmap = colormaps["tab10" if traj.shape[1] <= 10 else "tab20"]
    rel = traj[0] - traj[0, :, :, :1, :]  # [n_ctx, N, T, 2] minus each trajectory's first point
    for c in range(rel.shape[0]):
        colour = cmap(c % cmap.N)
        for e in range(rel.shape[1]):
            ax.plot(rel[c, e, :, 0], rel[c, e, :, 1], "-", color=colour, linewidth=1.0, alpha=0.6)
            ax.plot([rel[c, e, -1, 0]], [rel[c, e, -1, 1]], "o", color=colour, markersize=3)
    ax.plot([0], [0], "o", color="black", markersize=6, zorder=5)
    finite = rel[np.isfinite(rel)]
    lim = 1.1 * max(float(np.max(np.abs(finite))) if finite.size else 1.0, 1.0)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x - x0 (m)")
    ax.set_ylabel("y - y0 (m)")
    ax.grid(alpha=0.3)
    handles = [Line2D([], [], color=cmap(c % cmap.N), linewidth=2, label=labels[c]) for c in range(rel.shape[0])]
    handles.append(Line2D([], [], marker="o", color="black", linestyle="none", label="start"))
    ax.legend(handles=handles, fontsize=8, loc="upper left", framealpha=0.85)
    ax.set_title(title, fontsize=9)
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.08, top=0.94)
    return _save(fig, out / "diversity.png"), source


# ---------------------------------------------------------------------------------- curves
def _series(rows: Sequence[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, values) of the rows that hold ``key``; an episode statistic of an iteration in
    which no episode ended is NaN (runs written before the loop masked it logged 0 there)."""
    xs, ys = [], []
    for r in rows:
        if key in r and isinstance(r[key], (int, float)) and "env_steps" in r:
            xs.append(float(r["env_steps"]))
            no_episode = key in EPISODE_KEYS and r.get("episode/count") == 0
            ys.append(np.nan if no_episode else float(r[key]))
    return np.array(xs), np.array(ys)


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """NaN-aware centred moving mean."""
    if window <= 1 or y.size < 3:
        return y
    ok = np.isfinite(y)
    k = np.ones(window)
    num = np.convolve(np.where(ok, y, 0.0), k, mode="same")
    den = np.convolve(ok.astype(float), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.maximum(den, 1), np.nan)


def stage_boundaries(rows: Sequence[dict]) -> list[tuple[int, float, float, str]]:
    """(stage, first x, last x, maze) of each stage's rows, x = env steps."""
    out: list[list] = []
    for r in rows:
        if "stage" not in r or "env_steps" not in r:
            continue
        s, x = int(r["stage"]), float(r["env_steps"])
        if out and out[-1][0] == s:
            out[-1][2] = x
        else:
            out.append([s, x, x, str(r.get("maze", s))])
    return [tuple(o) for o in out]


def plot_curves(run: RunData, out: Path) -> tuple[Path, list[str]]:
    """curves.png; returns (path, notes about missing series)."""
    rows = run.metrics
    notes: list[str] = []
    fig = _figure(CURVES_FIGSIZE)
    axes = fig.subplots(2, 3).ravel()
    bounds = stage_boundaries(rows)
    for ax, (keys, title, ylabel) in zip(axes, CURVE_PANELS):
        ax.set_title(title, fontsize=10)
        x = y = np.array([])
        src = ""
        for key in keys:
            x, y = _series(rows, key)
            if x.size:
                src = key
                break
        if not x.size:
            if not rows:
                why = "no metrics.jsonl rows"
            elif keys[0] == STEPS_PER_SECOND:  # run directories written before it was logged there
                why = "not in metrics.jsonl\n(the run predates\nsteps/s logging)"
            else:
                why = f"not recorded for this algo\n({run.algo})"
            ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, fontsize=10, color="0.4")
            ax.set_xticks([])
            ax.set_yticks([])
            notes.append(f"{title}: {why.splitlines()[0]} ({keys[0]})")
            continue
        if keys[0] == "episode/return":
            per_seed = [r.get("episode/return_per_seed") for r in rows if "env_steps" in r]
            if per_seed and all(isinstance(p, list) for p in per_seed) and len(per_seed) == x.size:
                ps = np.array([[np.nan if v is None else v for v in p] for p in per_seed], float)
                if ps.ndim == 2:
                    ps[~np.isfinite(y)] = np.nan
                if ps.ndim == 2 and ps.shape[1] > 1:
                    for j in range(ps.shape[1]):
                        ax.plot(x, ps[:, j], "-", linewidth=0.6, alpha=0.35,
                                label=f"seed {run.seeds[j] if j < len(run.seeds) else j}")
        window = max(1, x.size // 50)
        ax.plot(x, y, "-", color="tab:blue", linewidth=0.8, alpha=0.45 if window > 1 else 1.0,
                marker="." if x.size < 30 else None, label=src)
        if window > 1:
            ax.plot(x, _smooth(y, window), "-", color="tab:blue", linewidth=1.8, label=f"moving mean over {window} points")
        for s, x0, x1, _ in bounds[1:]:
            prev = [b for b in bounds if b[0] == s - 1]
            xb = prev[0][2] if prev else x0
            ax.axvline(xb, color="0.5", linestyle="--", linewidth=0.8)
        ax.grid(alpha=0.3)
        ax.set_xlabel("env steps", fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        if len(ax.get_legend_handles_labels()[0]) > 1:
            ax.legend(fontsize=6, loc="best")
    if bounds:
        # stage names along the top of the first panel
        ax = axes[0]
        for s, x0, x1, maze in bounds:
            # on a white box above the curves and the dashed stage lines, so no line strikes it through
            ax.text((x0 + x1) / 2, 0.98, maze, transform=ax.get_xaxis_transform(), ha="center", va="top",
                    fontsize=7, color="0.3", zorder=10,
                    bbox=dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="none", alpha=0.9))
    fig.suptitle(f"{run.algo}: training curves (dashed lines: stage boundaries)", fontsize=11)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.07, top=0.9, wspace=0.22, hspace=0.35)
    return _save(fig, out / "curves.png"), notes


# ---------------------------------------------------------------------------------- NSD matrix
def plot_nsd_matrix(run: RunData, out: Path) -> Path:
    mat = 100 * run.nsd_matrix()  # [stages, mazes] percent
    n_st, n_m = mat.shape
    with np.errstate(invalid="ignore"):
        full = np.concatenate([mat, np.nanmean(mat, axis=1, keepdims=True) if n_m else mat], axis=1)
    fig = _figure(nsd_figsize(n_st, n_m))
    ax = fig.subplots()
    finite = full[np.isfinite(full)]
    vmin = min(0.0, float(finite.min())) if finite.size else 0.0
    vmax = max(100.0, float(finite.max())) if finite.size else 100.0
    im = ax.imshow(np.ma.masked_invalid(full), cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
    for i in range(n_st):
        for j in range(n_m + 1):
            v = full[i, j]
            txt = "-" if not np.isfinite(v) else f"{v:.1f}"
            bright = np.isfinite(v) and (v - vmin) / max(vmax - vmin, 1e-9) > 0.6
            ax.text(j, i, txt, ha="center", va="center", fontsize=8, color="black" if bright else "white",
                    fontweight="bold" if j == n_m else None)
    ax.axvline(n_m - 0.5, color="white", linewidth=2)
    ax.set_xticks(range(n_m + 1))
    ax.set_xticklabels(list(run.maze_names) + ["avg"], fontsize=8)
    stage_ids = [i for i, _ in run.stages] if len(run.stages) == n_st else list(range(n_st))
    ax.set_yticks(range(n_st))
    ax.set_yticklabels([f"after {i + 1} ({run.maze_names[min(i, n_m - 1)]})" for i in stage_ids], fontsize=8)
    ax.set_xlabel("evaluated maze", fontsize=8)
    ax.set_title(f"{run.algo}: NSD % (mean over seeds), row = after training stage", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02).ax.tick_params(labelsize=7)
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=1.4 / w, right=1 - 0.9 / w, bottom=0.6 / h, top=1 - 0.4 / h)
    return _save(fig, out / "nsd_matrix.png")


# ---------------------------------------------------------------------------------- video
class _Skip(Exception):
    """A reason to skip the video (one line for the log)."""


def _make_renderer(model, height: int, width: int):
    """mujoco.Renderer (its own function so the tests can make GL fail)."""
    import mujoco

    return mujoco.Renderer(model, height=height, width=width)


def _render_model(maze: mazes_lib.Maze, cell: float):
    """brax's ant on a floor plus the maze's wall boxes and a goal pad (for rendering only)."""
    import xml.etree.ElementTree as ET

    import mujoco

    from cdan_jax.scene import brax_ant_xml_path

    root = ET.parse(str(brax_ant_xml_path())).getroot()
    for custom in root.findall("custom"):
        root.remove(custom)
    world = root.find("worldbody")
    centres, half = mazes_lib.wall_boxes(maze, cell)
    f = lambda v: " ".join(f"{float(x):.4f}" for x in v)
    for k, (c, h) in enumerate(zip(centres, half)):
        ET.SubElement(world, "geom", name=f"render_wall_{k}", type="box", pos=f(c), size=f(h),
                      contype="0", conaffinity="0", rgba="0.55 0.55 0.62 1")
    g = maze.cell_center(maze.goal, cell)
    s = maze.cell_center(maze.start, cell)
    ET.SubElement(world, "geom", name="render_goal", type="box", pos=f([g[0], g[1], 0.01]),
                  size=f([cell / 2, cell / 2, 0.01]), contype="0", conaffinity="0", rgba="1 0.15 0.15 0.5")
    ET.SubElement(world, "geom", name="render_start", type="cylinder", pos=f([s[0], s[1], 0.01]),
                  size="0.3 0.01", contype="0", conaffinity="0", rgba="0.1 0.2 1 0.6")
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def _restore_state(run: RunData):
    """(Trainer, TrainState [S seeds]) from the run's latest readable orbax checkpoint."""
    import jax

    from cdan_jax.config import TrainConfig
    from cdan_jax.experiment import Checkpoints
    from cdan_jax.trainer import Trainer

    ck_dir = run.run_dir / "checkpoints"
    if not ck_dir.is_dir():
        raise _Skip(f"{run.run_dir} has no checkpoints/")
    ckpt = Checkpoints(ck_dir)
    try:
        if ckpt.latest() is None:
            raise _Skip(f"{ck_dir} holds no checkpoint")
        trainer = Trainer(TrainConfig.from_dict(run.config))
        if [m.name for m in trainer.maze_list] != list(run.maze_names):
            raise _Skip("the config's curriculum does not match the evaluated mazes")
        abstract = jax.eval_shape(trainer.init)  # shapes only: nothing is compiled or allocated
        found = ckpt.restore_newest_good(abstract, log=print, set_aside=False)  # the report changes nothing
        if found is None:
            raise _Skip(f"{ck_dir} holds no readable checkpoint")
        state = found[0]
    finally:
        ckpt.close()
    return trainer, state


def final_policy_qpos(trainer, state, steps: int, seed_index: int = 0, seed: int = 12345):
    """One evaluation episode per maze with the deterministic policy of seed ``seed_index``.

    Returns ``qpos`` [n_mazes, steps + 1, nq] (row 0: the start pose; frozen after the first
    done) and ``lengths`` int [n_mazes] (control steps until the first done, or ``steps``): the
    episode is ``qpos[m, :lengths[m] + 1]``. Every seed is evaluated (one vmapped program, as in
    training); the others are dropped.
    """
    import jax

    ev = jax.device_get(trainer.evaluate(state, jax.random.PRNGKey(seed), episodes=1, steps=steps,
                                         record_qpos=True))
    return np.asarray(ev.qpos[seed_index, :, 0]), np.asarray(ev.lengths[seed_index, :, 0])


def make_videos(run: RunData, out: Path, steps: int = 200, every: int = 2,
                size: tuple[int, int] = (240, 320), log=print) -> list[Path]:
    """video_<maze>.gif per maze (every ``every``-th control step, ``size`` = (height, width)
    pixels); on any failure one line is logged and nothing is written."""
    gl = os.environ.get("MUJOCO_GL", "")
    try:
        import mujoco

        model0 = _render_model(run.mazes[0], run.cell_size)
        renderer = _make_renderer(model0, *size)
        renderer.close()
    except Exception as e:
        log(f"report: video skipped: no working GL backend for mujoco.Renderer (MUJOCO_GL={gl or 'unset'}; "
            f"try MUJOCO_GL=egl or osmesa): {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        return []
    try:
        from PIL import Image

        limit = int(run.config.get("episode_length") or 0)  # the env's time limit ends the episode
        steps = max(1, min(steps, limit) if limit > 0 else steps)
        trainer, state = _restore_state(run)
        qpos, lengths = final_policy_qpos(trainer, state, steps)
        paths = []
        for m, maze in enumerate(run.mazes):
            model = _render_model(maze, run.cell_size)
            if model.nq != qpos.shape[-1]:
                raise _Skip(f"render model has nq {model.nq}, the policy's states {qpos.shape[-1]}")
            data = mujoco.MjData(model)
            last = int(lengths[m])
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.distance, cam.elevation, cam.azimuth = 12.0, -60.0, 90.0
            frames = []
            renderer = _make_renderer(model, *size)
            try:
                for t in list(range(0, last + 1, every)) + ([last] if last % every else []):
                    data.qpos[:] = qpos[m, t]
                    mujoco.mj_kinematics(model, data)
                    cam.lookat[:] = [qpos[m, t, 0], qpos[m, t, 1], 0.3]
                    renderer.update_scene(data, camera=cam)
                    frames.append(Image.fromarray(np.asarray(renderer.render())))
            finally:
                renderer.close()
            path = out / f"video_{maze.name}.gif"
            # real-time pace: env.dt seconds per control step (5 physics steps of 0.01 s by default)
            frames[0].save(path, save_all=True, append_images=frames[1:],
                           duration=int(round(1000 * float(trainer.env.dt) * every)), loop=0)
            paths.append(path)
        return paths
    except Exception as e:  # the video is optional: never fail the report
        msg = str(e).splitlines()[0] if str(e) else ""
        log(f"report: video skipped: {msg if isinstance(e, _Skip) else type(e).__name__ + ': ' + msg}")
        return []


# ---------------------------------------------------------------------------------- Table 1
@dataclasses.dataclass
class Table1Data:
    directory: Path
    maze_names: list[str]
    models: dict[str, dict]  # algo -> {sd_units, nsd_percent, nsd_percent_per_seed, nsd_percent_std, reward,
    #                                   sd_units_per_seed ([S, n] or None), subdir (Path or None)}
    paper: dict[str, dict]
    table_md: str | None
    notes: list[str]


def _algo_key(a: str) -> tuple:
    return (ALGO_ORDER.index(a) if a in ALGO_ORDER else len(ALGO_ORDER), a)


def _looks_like_table1(d: Path) -> bool:
    if not d.is_dir() or (d / "config.json").is_file():
        return False
    return (d / "table1.json").is_file() or any((s / "config.json").is_file() for s in d.iterdir() if s.is_dir())


def load_table1(directory) -> Table1Data:
    d = Path(directory)
    if not d.is_dir():
        raise ReportError(f"Table 1 directory {d} does not exist")
    notes: list[str] = []
    subdirs: dict[str, Path] = {}
    for sub in sorted(p for p in d.iterdir() if p.is_dir()):
        if (sub / "config.json").is_file():
            try:
                subdirs[str(json.loads((sub / "config.json").read_text()).get("algo", sub.name))] = sub
            except json.JSONDecodeError:
                notes.append(f"{sub}/config.json is not valid JSON")
    models: dict[str, dict] = {}
    names: list[str] = []
    paper_rows: dict[str, dict] = {}
    if (d / "table1.json").is_file():
        payload = json.loads((d / "table1.json").read_text())
        names = list(payload.get("mazes", []))
        paper_rows = dict(payload.get("paper") or {})
        for algo, m in (payload.get("models") or {}).items():
            models[algo] = {k: m.get(k) for k in ("sd_units", "nsd_percent", "nsd_percent_per_seed",
                                                   "nsd_percent_std", "reward")}
    else:
        notes.append("no table1.json: numbers gathered from each model's results.json")
        for algo, sub in subdirs.items():
            if not (sub / "results.json").is_file():
                notes.append(f"{sub} has no results.json (model not finished a stage?)")
                continue
            r = json.loads((sub / "results.json").read_text())
            names = names or list(r["mazes"])
            models[algo] = {"sd_units": [r["final"][n]["sd_units"] for n in r["mazes"]],
                            "nsd_percent": r["average_nsd_percent"],
                            "nsd_percent_per_seed": r.get("average_nsd_percent_per_seed"),
                            "nsd_percent_std": r.get("average_nsd_percent_std"), "reward": r.get("mean_return")}
    if not models:
        raise ReportError(f"{d} has neither table1.json nor model subdirectories with results.json")
    if tuple(names) != paper.TABLE1_MAZES:
        paper_rows = {}  # the paper's numbers are for Table 1's seven mazes in its order only
    elif not paper_rows:
        paper_rows = paper.table1_json()
    for algo, m in models.items():
        sub = subdirs.get(algo)
        if sub is None:
            for cand in (d / algo.replace("+", "_"), d / algo):
                if cand.is_dir():
                    sub = cand
        m["subdir"] = sub
        m["sd_units_per_seed"] = None
        if sub is not None:
            files = sorted((int(re.fullmatch(r"stage_(\d+)\.npz", p.name).group(1)), p)
                           for p in (sub / "eval").glob("stage_*.npz") if re.fullmatch(r"stage_(\d+)\.npz", p.name))
            if files:
                try:
                    sd = _load_npz(files[-1][1], ("sd_units",))["sd_units"]
                    if sd.ndim == 2 and sd.shape[1] == len(names):
                        m["sd_units_per_seed"] = np.asarray(sd, float)
                except ReportError as e:
                    notes.append(str(e))
    models = dict(sorted(models.items(), key=lambda kv: _algo_key(kv[0])))
    table_md = (d / "table1.md").read_text() if (d / "table1.md").is_file() else None
    return Table1Data(directory=d, maze_names=names, models=models, paper=paper_rows, table_md=table_md, notes=notes)


def plot_table1(t1: Table1Data, out: Path) -> Path:
    from matplotlib import colormaps

    fig = _figure(TABLE1_FIGSIZE)
    ax0, ax1 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 2.6]})
    algos = list(t1.models)
    colours = {a: colormaps["tab10"](i % 10) for i, a in enumerate(algos)}
    xs = np.arange(len(algos))
    has_paper = any(a in t1.paper for a in algos)
    w = 0.38 if has_paper else 0.6
    for i, a in enumerate(algos):
        m = t1.models[a]
        per_seed = [v for v in (m.get("nsd_percent_per_seed") or []) if v is not None]
        std = m.get("nsd_percent_std")
        std = float(np.std(per_seed)) if std is None and per_seed else (float(std) if std is not None else 0.0)
        x = xs[i] - (w / 2 if has_paper else 0)
        ax0.bar(x, float(m["nsd_percent"]), w, yerr=std, capsize=4, color=colours[a],
                label="ours (mean ± std over seeds)" if i == 0 else None)
        if per_seed:
            ax0.plot([x] * len(per_seed), per_seed, "k.", markersize=5, alpha=0.7,
                     label="per seed" if i == 0 else None)
        ax0.text(x, max([float(m["nsd_percent"]) + std] + per_seed) + 1, f"{float(m['nsd_percent']):.1f}", ha="center",
                 va="bottom", fontsize=7)
        if a in t1.paper:
            ax0.bar(xs[i] + w / 2, float(t1.paper[a]["nsd_percent"]), w, facecolor="none",
                    edgecolor=colours[a], hatch="//", linewidth=1.2,
                    label="paper (Table 1)" if a == next(b for b in algos if b in t1.paper) else None)
    tops = [float(t1.models[a]["nsd_percent"]) + float(t1.models[a].get("nsd_percent_std") or 0) for a in algos]
    tops += [float(v) for a in algos for v in (t1.models[a].get("nsd_percent_per_seed") or []) if v is not None]
    tops += [float(t1.paper[a]["nsd_percent"]) for a in algos if a in t1.paper]
    ax0.set_ylim(min(0.0, min(tops)), max(tops) * 1.3 + 1)
    ax0.set_xticks(xs)
    ax0.set_xticklabels(algos)
    ax0.set_ylabel("% NSD (final, mean over mazes)")
    ax0.set_title("average NSD per model", fontsize=10)
    ax0.grid(axis="y", alpha=0.3)
    ax0.legend(fontsize=7, loc="upper left")
    # per-maze SD grouped bars
    n = len(t1.maze_names)
    gx = np.arange(n)
    bw = 0.8 / max(len(algos), 1)
    for i, a in enumerate(algos):
        m = t1.models[a]
        sd = np.array([np.nan if v is None else v for v in m["sd_units"]], float)
        per = m.get("sd_units_per_seed")
        err = per.std(axis=0) if per is not None and per.shape[0] > 1 else None
        pos = gx - 0.4 + bw * (i + 0.5)
        ax1.bar(pos, sd, bw, yerr=err, capsize=2, color=colours[a], label=a)
        if a in t1.paper and len(t1.paper[a].get("sd_units", [])) == n:
            ax1.plot(pos, t1.paper[a]["sd_units"], "D", color=colours[a], markeredgecolor="black",
                     markersize=4, label=f"{a} (paper)")
    try:
        dist = [mazes_lib.start_goal_distance(mazes_lib.resolve_maze(nm)) / UNIT_M for nm in t1.maze_names]
        for j, dv in enumerate(dist):
            ax1.hlines(dv, j - 0.45, j + 0.45, color="black", linewidth=1.2,
                       label="start distance" if j == 0 else None)
    except Exception:
        pass
    lo, hi = ax1.get_ylim()
    ax1.set_ylim(lo, hi + 0.3 * (hi - lo))  # room for the legend
    ax1.axhline(0, color="black", linewidth=0.6)
    ax1.set_xticks(gx)
    ax1.set_xticklabels(t1.maze_names)
    ax1.set_ylabel("shortened distance SD (2 m units)")
    ax1.set_title("final SD per maze (error bars: std over seeds; diamonds: paper)", fontsize=10)
    ax1.grid(axis="y", alpha=0.3)
    ax1.legend(fontsize=7, ncol=2, loc="upper left")
    fig.suptitle(f"Table 1 reproduction: {t1.directory}", fontsize=11)
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.08, top=0.88, wspace=0.18)
    return _save(fig, out / "table1.png")


# ---------------------------------------------------------------------------------- report.md
def _demote(md: str, levels: int = 2) -> str:
    """Markdown with every ATX heading pushed down ``levels`` levels (to embed under ours)."""
    return "\n".join(("#" * levels + line) if re.match(r"#{1,6} ", line) else line for line in md.splitlines())


def _fallback_results_md(run: RunData) -> str:
    """The NSD matrix of a run without results.md (from results.json or eval/stage_*.npz)."""
    return "\n".join(["NSD[stage, maze] (%, mean over seeds; computed from eval/stage_*.npz):", "",
                      *runfiles.nsd_matrix_markdown(run.nsd_matrix(), run.maze_names,
                                                    stages=[i + 1 for i, _ in run.stages])])


def _img(path: Path, out: Path, alt: str) -> str:
    return f"![{alt}]({os.path.relpath(path, out)})"


def _run_sections(run: RunData, out: Path, video: bool, log=print) -> list[str]:
    traj_paths = plot_trajectories(run, out)
    div_path, div_note = plot_diversity(run, out)
    curves_path, curve_notes = plot_curves(run, out)
    nsd_path = plot_nsd_matrix(run, out)
    stage, ev = run.final
    n = len(run.maze_names)
    avg = (run.results or {}).get("average_nsd_percent")
    if avg is None:
        avg = 100 * float(np.mean(np.asarray(ev["nsd"], float)))
    cfg = run.config
    lines = [f"# Report: {run.algo}, seeds {run.seeds}", "",
             f"Run directory `{run.run_dir}`; {len(run.stages)} of {n} stage evaluations "
             f"(last: after stage {stage}, {run.maze_names[min(stage, n - 1)]}).", "",
             "| | |", "|---|---|",
             f"| algorithm | {run.algo} |", f"| seeds | {', '.join(map(str, run.seeds))} |",
             f"| mazes (curriculum order) | {', '.join(run.maze_names)} |",
             f"| env steps per stage | {cfg.get('stage_steps', '?'):,} |" if isinstance(cfg.get("stage_steps"), int)
             else f"| env steps per stage | {cfg.get('stage_steps', '?')} |",
             f"| envs x unroll | {cfg.get('num_envs', '?')} x {cfg.get('unroll_length', '?')} |",
             f"| evaluation episodes per maze | {np.asarray(ev['trajectories']).shape[2]} |",
             f"| average NSD (final) | {avg:.2f}% (paper baseline {paper.BASELINE_NSD_PERCENT:.2f}%, "
             f"CDAN {paper.CDAN_NSD_PERCENT:.2f}%) |", ""]
    if run.notes:
        lines += ["Notes:", ""] + [f"- {x}" for x in run.notes] + [""]
    lines += ["## Results", "", _demote(run.results_md, 2) if run.results_md else _fallback_results_md(run), "",
              "## NSD after each stage", "",
              "NSD[after stage i, maze] in percent, mean over seeds; the last column is the average over mazes.",
              "", _img(nsd_path, out, "NSD matrix"), "",
              "## Trajectories of the final policy", "",
              "Each maze top-down (4 m cells; walls grey, start blue dot, goal red star in the shaded goal "
              "cell) with the evaluation trajectories of seed 0 (torso x-y, one colour per episode, dot = "
              "where it ended). Panel titles: seed 0's NSD and success rate.", "",
              _img(traj_paths[0], out, "final trajectories"), "",
              "## Trajectories after each stage", "",
              "After stage i the policy is shown on the mazes trained so far (0..i).", ""]
    for (i, _), p in zip(run.stages, traj_paths[1:]):
        lines += [f"After stage {i} ({run.maze_names[min(i, n - 1)]}):", "", _img(p, out, f"stage {i}"), ""]
    lines += ["## Diversity", "", div_note, "", _img(div_path, out, "diversity"), "",
              "## Training curves", "",
              "Per training iteration (mean over seeds; thin lines: single seeds) against env steps, dashed "
              "lines at the stage boundaries.", ""]
    if curve_notes:
        lines += ["Missing panels: " + "; ".join(curve_notes) + ".", ""]
    lines += [_img(curves_path, out, "training curves"), ""]
    if video:
        said: list[str] = []
        vids = make_videos(run, out, log=lambda m: (said.append(m), log(m)))
        lines += ["## Videos", ""]
        if vids:
            lines += ["The final policy (seed 0, deterministic) for up to 200 control steps per maze, every 2nd "
                      "step, MuJoCo's offscreen renderer.", ""]
            lines += [f"{p.stem[6:]}: {_img(p, out, p.stem)}" for p in vids] + [""]
        else:
            why = said[-1].split("video skipped: ", 1)[-1] if said else "see the command's output"
            lines += [f"Skipped: {why}", ""]
    return lines


def _table1_sections(t1: Table1Data, out: Path, log=print) -> list[str]:
    path = plot_table1(t1, out)
    lines = ["# Table 1", "", f"Directory `{t1.directory}`: {', '.join(t1.models)}.", "",
             "Left: final % NSD per model (bars: mean over seeds, error bars: std over seeds, dots: seeds; "
             "hatched: the paper's value). Right: final shortened distance per maze in 2 m units "
             "(error bars: std over seeds; diamonds: the paper; black lines: the start-to-goal distance).", "",
             _img(path, out, "Table 1"), ""]
    if t1.notes:
        lines += ["Notes:", ""] + [f"- {x}" for x in t1.notes] + [""]
    if t1.table_md:
        lines += [_demote(t1.table_md, 1), ""]
    else:
        lines += runfiles.md_header(["model", *t1.maze_names, "% NSD", "reward"])
        for a, m in t1.models.items():
            lines.append(runfiles.sd_row_markdown(
                a, m["sd_units"], f"{float(m['nsd_percent']):.2f} ± {float(m.get('nsd_percent_std') or 0):.2f}",
                runfiles.fmt(m.get("reward"), 2)))
        lines.append("")
    links = []
    for a, m in t1.models.items():
        sub = m.get("subdir")
        if sub is None:
            continue
        sub_out = sub if out.resolve() == t1.directory.resolve() else out / sub.name
        try:
            rep = make_report(sub, out_dir=sub_out)
            links.append(f"- [{a}]({os.path.relpath(rep, out)})")
        except ReportError as e:
            links.append(f"- {a}: no report ({e})")
    if links:
        lines += ["Per-model reports:", ""] + links + [""]
    return lines


def make_report(run_dir=None, out_dir=None, video: bool = False, table1_dir=None) -> Path:
    """Writes the figures and report.md; returns the path of report.md.

    ``run_dir``: a run directory (or a Table 1 directory, treated as ``table1_dir``).
    ``out_dir``: where to write (default: the run directory, else the Table 1 directory).
    """
    run_dir = Path(run_dir) if run_dir is not None else None
    table1_dir = Path(table1_dir) if table1_dir is not None else None
    if run_dir is not None and table1_dir is None and _looks_like_table1(run_dir):
        run_dir, table1_dir = None, run_dir
    if run_dir is None and table1_dir is None:
        raise ReportError("nothing to report: give RUN_DIR and/or --table1 DIR")
    run = load_run(run_dir) if run_dir is not None else None
    t1 = load_table1(table1_dir) if table1_dir is not None else None
    out = Path(out_dir) if out_dir is not None else (run_dir if run_dir is not None else table1_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    if run is not None:
        lines += _run_sections(run, out, video)
    if t1 is not None:
        if lines:
            lines += [""]
        lines += _table1_sections(t1, out)
    path = out / "report.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cdan_jax.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", nargs="?", metavar="RUN_DIR", help="run directory (train.py --run-dir)")
    p.add_argument("--out", metavar="DIR", default=None, help="output directory (default: RUN_DIR)")
    p.add_argument("--video", action="store_true",
                   help="also render video_<maze>.gif of the final policy (needs a checkpoint and GL)")
    p.add_argument("--table1", metavar="DIR", default=None,
                   help="a Table 1 directory (cdan_jax.experiments.table1 --out): draw table1.png")
    args = p.parse_args(argv)
    try:
        path = make_report(args.run_dir, out_dir=args.out, video=args.video, table1_dir=args.table1)
    except ReportError as e:
        print(f"report: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
