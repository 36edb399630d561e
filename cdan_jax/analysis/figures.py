"""The report's figures (PNG, matplotlib without pyplot) of a loaded run or Table 1 directory.

  trajectories_final.png / trajectories_stage_<i>.png   `plot_trajectories`
  diversity.png     `plot_diversity`
  curves.png        `plot_curves`: metrics.jsonl against env steps, stage boundaries dashed
  maze_curves.png   `plot_maze_curves`: the per-maze training curves (maze/<name>/...), one line per maze
  reward_curves.png `plot_reward_curves`: each env reward term (reward/<term>) per env step, and their sum
  nsd_matrix.png    `plot_nsd_matrix`
  table1.png        `plot_table1`

Conventions (cdan_jax.env.mazes): world x = column, y up, row 0 at the top.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from cdan_jax.analysis.rundir import CELL_SIZE, RunData, Table1Data
from cdan_jax.env import mazes as mazes_lib
from cdan_jax.env.distance import start_goal_distance
from cdan_jax.paper import UNIT_M
from cdan_jax.runfiles import (EPISODE_KEYS, MAZE_METRIC_PREFIX, REWARD_PER_STEP, REWARD_PREFIX, REWARD_TERMS,
                               STEPS_PER_SECOND, maze_curve_names)

__all__ = ["DPI", "CURVES_FIGSIZE", "DIVERSITY_FIGSIZE", "TABLE1_FIGSIZE", "traj_figsize", "nsd_figsize",
           "MAZE_CURVES_FIGSIZE", "draw_maze", "plot_trajectories", "plot_diversity", "plot_curves",
           "plot_maze_curves", "REWARD_CURVES_FIGSIZE", "plot_reward_curves", "stage_boundaries",
           "plot_nsd_matrix", "plot_table1"]

DPI = 100
# Figure sizes in inches. Every size is a multiple of 1/4 inch so that size x DPI is an
# exact integer number of pixels (the tests check the PNGs' pixel sizes).
PANEL_IN = 3.5
TITLE_IN = 0.75
CURVES_FIGSIZE = (15.0, 8.0)
MAZE_CURVES_FIGSIZE = (15.0, 4.5)
REWARD_CURVES_FIGSIZE = (16.0, 7.5)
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
MAZE_CURVE_PANELS = (  # (metric under maze/<name>/, title, y-axis label); cdan_jax.algo.rollout.maze_metrics
    ("progress_per_step", "progress toward the goal per env step, per maze", "progress per step"),
    ("success", "episode success, per maze", "fraction of ended episodes"),
)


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
    """One panel per maze id: the maze and ev's N trajectories of row 0 of [S] (run.shown_seed)."""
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
    seed = run.shown_seed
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
        title = f"{run.algo}: empty-square rollouts by context (seed {run.shown_seed})"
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


def _style_curve_axes(ax, bounds, ylabel: str) -> None:
    """A curve panel against env steps: dashed lines at the stage boundaries (the last x of each
    stage before the next), grid, labels."""
    for s, x0, _, _ in bounds[1:]:
        prev = [b for b in bounds if b[0] == s - 1]
        ax.axvline(prev[0][2] if prev else x0, color="0.5", linestyle="--", linewidth=0.8)
    ax.grid(alpha=0.3)
    ax.set_xlabel("env steps", fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))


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
        _style_curve_axes(ax, bounds, ylabel)
        if len(ax.get_legend_handles_labels()[0]) > 1:
            ax.legend(fontsize=6, loc="best")
    if bounds:
        # stage names along the top of the first panel, in headroom added above the curves so that
        # no label covers a curve's highest points
        ax = axes[0]
        lo, hi = ax.get_ylim()
        ax.set_ylim(lo, hi + 0.12 * (hi - lo))
        for s, x0, x1, maze in bounds:
            # on a white box above the curves and the dashed stage lines, so no line strikes it through
            ax.text((x0 + x1) / 2, 0.98, maze, transform=ax.get_xaxis_transform(), ha="center", va="top",
                    fontsize=7, color="0.3", zorder=10,
                    bbox=dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="none", alpha=0.9))
    fig.suptitle(f"{run.algo}: training curves (dashed lines: stage boundaries)", fontsize=11)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.07, top=0.9, wspace=0.22, hspace=0.35)
    return _save(fig, out / "curves.png"), notes


def plot_maze_curves(run: RunData, out: Path) -> Path | None:
    """maze_curves.png: each maze's training curve (``maze/<name>/<metric>``, mean over seeds) in
    curriculum order, one colour per maze; a maze is NaN (a gap) before its first stage. None for a
    run directory written before the per-maze metrics were logged."""
    rows = run.metrics
    if not any(k.startswith(MAZE_METRIC_PREFIX) for r in rows for k in r):
        return None
    fig = _figure(MAZE_CURVES_FIGSIZE)
    axes = fig.subplots(1, len(MAZE_CURVE_PANELS))
    bounds = stage_boundaries(rows)
    colours = [f"C{i % 10}" for i in range(len(run.maze_names))]
    for ax, (metric, title, ylabel) in zip(axes, MAZE_CURVE_PANELS):
        ax.set_title(title, fontsize=10)
        for name, colour in zip(maze_curve_names(run.maze_names), colours):
            x, y = _series(rows, f"{MAZE_METRIC_PREFIX}{name}/{metric}")
            if not np.isfinite(y).any():
                continue
            window = max(1, x.size // 50)
            # as in plot_curves: the moving mean only where it differs from the per-iteration line
            ax.plot(x, y, "-", color=colour, linewidth=0.6 if window > 1 else 1.6, alpha=0.3 if window > 1 else 1.0,
                    marker="." if x.size < 30 else None, label=None if window > 1 else name)
            if window > 1:
                ax.plot(x, _smooth(y, window), "-", color=colour, linewidth=1.6, label=name)
        _style_curve_axes(ax, bounds, ylabel)
        if ax.lines:
            ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"{run.algo}: training curves per maze (thin: per iteration; thick: moving mean; dashed: "
                 "stage boundaries)", fontsize=11)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.12, top=0.85, wspace=0.18)
    return _save(fig, out / "maze_curves.png")


def plot_reward_curves(run: RunData, out: Path) -> Path | None:
    """reward_curves.png: the reward per env step split into the env's terms (``reward/<term>``,
    mean over the iteration's batch and the seeds), one panel per term in REWARD_TERMS' order, then
    their sum (``env/reward_per_step``). Each panel has its own y scale: the healthy bonus is ~1 per
    step, progress a few hundredths. None for a run directory written before the terms were logged."""
    rows = run.metrics
    if not any(k.startswith(REWARD_PREFIX) for r in rows for k in r):
        return None
    panels = [(f"{REWARD_PREFIX}{t}", f"{t}") for t in REWARD_TERMS]
    panels.append((REWARD_PER_STEP, "sum of the terms (the reward)"))
    fig = _figure(REWARD_CURVES_FIGSIZE)
    axes = fig.subplots(2, math.ceil(len(panels) / 2)).ravel()
    bounds = stage_boundaries(rows)
    for ax, (key, title) in zip(axes, panels):
        ax.set_title(f"{title} ({key})", fontsize=9)
        x, y = _series(rows, key)
        if not np.isfinite(y).any():
            ax.text(0.5, 0.5, "not in metrics.jsonl", ha="center", va="center", transform=ax.transAxes,
                    fontsize=10, color="0.4")
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        window = max(1, x.size // 50)
        colour = "black" if key == REWARD_PER_STEP else "tab:green"
        # as in plot_curves: the moving mean only where it differs from the per-iteration line
        ax.plot(x, y, "-", color=colour, linewidth=0.8, alpha=0.45 if window > 1 else 1.0,
                marker="." if x.size < 30 else None, label=key)
        if window > 1:
            ax.plot(x, _smooth(y, window), "-", color=colour, linewidth=1.8, label=f"moving mean over {window} points")
        _style_curve_axes(ax, bounds, "per env step")
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    fig.suptitle(f"{run.algo}: the reward per env step by term, training envs (dashed lines: stage boundaries)",
                 fontsize=11)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.08, top=0.89, wspace=0.25, hspace=0.4)
    return _save(fig, out / "reward_curves.png")


# ---------------------------------------------------------------------------------- NSD matrix
def plot_nsd_matrix(run: RunData, out: Path) -> Path:
    """nsd_matrix.png: NSD[after stage, maze] in percent (mean over seeds), the average column apart."""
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



# ---------------------------------------------------------------------------------- Table 1
def plot_table1(t1: Table1Data, out: Path) -> Path:
    """table1.png: % NSD per model (seed spread, the paper's bar hatched) and the final SD per maze."""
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
    # more than the four models (rows named by their directories): slanted, or the names overlap
    ax0.set_xticklabels(algos, rotation=30 if len(algos) > 4 else 0, ha="right" if len(algos) > 4 else "center")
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
        dist = [start_goal_distance(mazes_lib.resolve_maze(nm)) / UNIT_M for nm in t1.maze_names]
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
