"""Figures and a Markdown report for a finished (or partly finished) run directory.

    python -m cdan_jax.analysis.report RUN_DIR [--out DIR] [--video]
    python -m cdan_jax.analysis.report --table1 runs/table1            # the four models of Table 1
    python -m cdan_jax.analysis.report RUN_DIR --table1 runs/table1    # both in one report.md

Writes into RUN_DIR (or ``--out DIR``) PNG figures and ``report.md`` that shows them
with relative links:

  trajectories_final.png     every maze top-down (walls, start, goal cell), the final
                             policy's evaluation trajectories (the run's first seed), one panel per maze
  trajectories_stage_<i>.png the same after stage i for the mazes trained so far (1..i);
                             stages count from 1 as in the console and eval/stage_<i>.npz
  diversity.png              trajectories relative to their start, coloured by context
                             (maze id); from ``eval/diversity.npz`` when the trainer wrote
                             one, else the final maze evaluations
  curves.png                 training curves vs env steps with stage boundaries: return,
                             policy entropy, discriminator accuracy, self-correction rate,
                             steps/s, learning rate (all from metrics.jsonl; runs written
                             before steps/s was logged there show that panel empty)
  maze_curves.png            each maze's progress per step and episode success in training,
                             one line per maze (runs written before the per-maze metrics
                             were logged have none)
  reward_curves.png          the training reward per env step split into the env's terms
                             (reward/<term>) and their sum (runs written before the terms
                             were logged have none)
  nsd_matrix.png             NSD[after stage i, maze] heat map in percent
  table1.png                 (--table1) % NSD per model with the seed spread, per-maze SD
  video_<maze>.gif           (--video) the final policy in each maze, MuJoCo offscreen
                             renderer (MUJOCO_GL, default egl); skipped with one line when
                             no GL backend works

A run directory lacking a piece the report needs (config.json, eval/stage_*.npz) is an
error naming it (exit code 2, no traceback); a run with only some stages done still gets
figures for those stages.

Conventions (cdan_jax.env.mazes): world x = column, y up, row 0 at the top; cells of the run's
env.cell_size (config.json), 4 m (the EnvConfig default) where an older config.json has none.

The report reads only the run's files (cdan_jax.analysis.rundir); the video alone restores the
checkpoint and runs the evaluation (cdan_jax.analysis.video).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from cdan_jax import paper, runfiles
from cdan_jax.analysis.figures import (plot_curves, plot_diversity, plot_maze_curves, plot_nsd_matrix,
                                       plot_reward_curves, plot_table1, plot_trajectories)
from cdan_jax.analysis.rundir import ReportError, RunData, Table1Data, load_run, load_table1, looks_like_table1
from cdan_jax.analysis.video import make_videos

__all__ = ["make_report", "main", "ReportError"]


def _demote(md: str, levels: int = 2) -> str:
    """Markdown with every ATX heading pushed down ``levels`` levels (to embed under ours)."""
    return "\n".join(("#" * levels + line) if re.match(r"#{1,6} ", line) else line for line in md.splitlines())


def _fallback_results_md(run: RunData) -> str:
    """The NSD matrix of a run without results.md (from results.json or eval/stage_*.npz)."""
    return "\n".join(["NSD[stage, maze] (%, mean over seeds; computed from eval/stage_*.npz):", "",
                      *runfiles.nsd_matrix_markdown(run.nsd_matrix(), run.maze_names,
                                                    stages=[i + 1 for i, _ in run.stages])])


def _img(path: Path, out: Path, alt: str) -> str:
    """A Markdown image link relative to the report's directory."""
    return f"![{alt}]({os.path.relpath(path, out)})"


def _stage_steps_cell(cfg: dict) -> str:
    """The env steps a stage trained (`TrainConfig.stage_steps_text`), from the run's config.json
    dict; what it holds as it is where that does not read as a config."""
    from cdan_jax.config import TrainConfig

    try:
        return TrainConfig.from_dict(cfg).stage_steps_text(unit="")
    except Exception:  # noqa: BLE001 - a config.json of another version: show its field
        return f"{cfg.get('stage_steps', '?')}"


def _run_sections(run: RunData, out: Path, video: bool, log=print) -> list[str]:
    """The run's part of report.md (its figures are drawn on the way)."""
    traj_paths = plot_trajectories(run, out)
    div_path, div_note = plot_diversity(run, out)
    curves_path, curve_notes = plot_curves(run, out)
    maze_curves_path = plot_maze_curves(run, out)
    reward_curves_path = plot_reward_curves(run, out)
    nsd_path = plot_nsd_matrix(run, out)
    stage, ev = run.final
    n = len(run.maze_names)
    avg = (run.results or {}).get("average_nsd_percent")
    if avg is None:
        avg = 100 * float(np.mean(np.asarray(ev["nsd"], float)))
    cfg = run.config
    # the figures show row 0 of the eval arrays' [S] axis: name its seed id, not its index
    shown = (f"seed {run.shown_seed}" if len(run.seeds) == 1
             else f"seed {run.shown_seed} (the first of seeds {', '.join(map(str, run.seeds))})")
    lines = [f"# Report: {run.algo}, seeds {run.seeds}", "",
             f"Run directory `{run.run_dir}`; {len(run.stages)} of {n} stage evaluations "
             f"(last: after stage {stage + 1}, {run.maze_names[min(stage, n - 1)]}).", "",
             "| | |", "|---|---|",
             f"| algorithm | {run.algo} |", f"| seeds | {', '.join(map(str, run.seeds))} |",
             f"| mazes (curriculum order) | {', '.join(run.maze_names)} |",
             f"| env steps per stage | {_stage_steps_cell(cfg)} |",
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
              f"cell) with the evaluation trajectories of {shown} (torso x-y, one colour per episode, dot = "
              f"where it ended). Panel titles: seed {run.shown_seed}'s NSD and success rate.", "",
              _img(traj_paths[0], out, "final trajectories"), "",
              "## Trajectories after each stage", "",
              f"After stage i the policy ({shown}) is shown on the mazes trained so far (1..i).", ""]
    for (i, _), p in zip(run.stages, traj_paths[1:]):  # i counts from 0, the stages a user sees from 1
        lines += [f"After stage {i + 1} ({run.maze_names[min(i, n - 1)]}):", "", _img(p, out, f"stage {i + 1}"), ""]
    lines += ["## Diversity", "", div_note, "", _img(div_path, out, "diversity"), "",
              "## Training curves", "",
              "Per training iteration (mean over seeds; thin lines: single seeds) against env steps, dashed "
              "lines at the stage boundaries.", ""]
    if curve_notes:
        lines += ["Missing panels: " + "; ".join(curve_notes) + ".", ""]
    lines += [_img(curves_path, out, "training curves"), ""]
    lines += ["### Per maze", "",
              "Each maze's envs in training: progress toward the goal per env step and the success of the "
              "episodes that ended (mean over seeds); a maze is absent before its stage.", ""]
    lines += ([_img(maze_curves_path, out, "training curves per maze"), ""] if maze_curves_path else
              ["Not in metrics.jsonl (the run predates the per-maze metrics, `maze/<name>/...`).", ""])
    lines += ["### Reward terms", "",
              "The training envs' reward per env step split into the env's terms (`reward/<term>`, mean over "
              "the iteration's batch and the seeds; each panel on its own scale), and their sum.", ""]
    lines += ([_img(reward_curves_path, out, "reward terms"), ""] if reward_curves_path else
              ["Not in metrics.jsonl (the run predates the reward terms, `reward/<term>`).", ""])
    if video:
        said: list[str] = []
        vids = make_videos(run, out, log=lambda m: (said.append(m), log(m)))
        lines += ["## Videos", ""]
        if vids:
            lines += [f"The final policy ({shown}, deterministic) for up to 200 control steps per maze, every 2nd "
                      "step, MuJoCo's offscreen renderer.", ""]
            lines += [f"{p.stem[6:]}: {_img(p, out, p.stem)}" for p in vids] + [""]
        else:
            why = said[-1].split("video skipped: ", 1)[-1] if said else "see the command's output"
            lines += [f"Skipped: {why}", ""]
    return lines


def _table1_sections(t1: Table1Data, out: Path) -> list[str]:
    """The Table 1 part of report.md, with a report per model linked below it."""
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
    if run_dir is not None and table1_dir is None and looks_like_table1(run_dir):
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
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m cdan_jax.analysis.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", nargs="?", metavar="RUN_DIR", help="run directory (train.py --run-dir)")
    p.add_argument("--out", metavar="DIR", default=None, help="output directory (default: RUN_DIR)")
    p.add_argument("--video", action="store_true",
                   help="also render video_<maze>.gif of the final policy (needs a checkpoint and GL)")
    p.add_argument("--table1", metavar="DIR", default=None,
                   help="a Table 1 directory (cdan_jax.run.table1 --out): draw table1.png")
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
