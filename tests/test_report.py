"""cdan_jax.analysis (the report) on fake but schema-correct run directories (no training; CPU, seconds).

The run directories are written by hand: config.json from TrainConfig (two mazes from a
temporary curriculum that lists line and corner1 by path), ~10 metrics.jsonl rows (steps/s in
every second one, as a run with two iterations per compiled call writes it), eval/stage_<i>.npz
with random arrays of the trainer's shapes, results.json/.md from cdan_jax.run.results.write_results.
Two opt-in tests (CDAN_SLOW_TESTS=1) render videos and train the smoke preset for real.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cdan_jax.analysis import figures, report, rundir, video
from cdan_jax.config import apply_preset
from cdan_jax.env import mazes as mazes_lib
from cdan_jax.run.results import write_results
from cdan_jax.runfiles import (MAZE_METRIC_PREFIX, REWARD_PER_STEP, REWARD_PREFIX, REWARD_TERMS, STEPS_PER_SECOND,
                               nsd_matrix_markdown)

REPO = Path(__file__).resolve().parents[1]
MAZES = ("line", "corner1")
S, N, T = 2, 3, 8  # seeds, episodes per maze, recorded points per trajectory


def sps_of(iteration: int) -> float:
    """The fake steps/s of the compiled call that ended with ``iteration``."""
    return 1000.0 + 10.0 * iteration


def maze_progress_of(iteration: int, maze: int) -> float:
    """The fake ``maze/<name>/progress_per_step`` of maze ``maze`` (curriculum index) at ``iteration``."""
    return 0.01 * iteration + maze


def reward_term_of(iteration: int, term: int) -> float:
    """The fake ``reward/<REWARD_TERMS[term]>`` at ``iteration``."""
    return (term + 1) * 0.1 - 0.001 * iteration


def write_run(d: Path, algo: str = "de+sc", stages: int = 2, rows_per_stage: int = 5,
              steps_per_second: bool = True, maze_metrics: bool = True, reward_terms: bool = True,
              seeds: tuple[int, ...] = (0, 1)) -> Path:
    """A fake run directory with `stages` finished stages of `seeds` (the eval arrays' [S] axis in
    that order; default 0, 1: S of them); without ``steps_per_second`` (or
    ``maze_metrics``, ``reward_terms``) its metrics.jsonl is that of a run written before steps/s (or
    the per-maze curves, the reward terms) were logged there. A maze's curves are NaN before its
    stage, as the trainer logs them."""
    d.mkdir(parents=True)
    S = len(seeds)  # noqa: N806 - the module's S for this run
    cur = d.parent / f"{d.name}.curriculum"
    cur.write_text("; test curriculum\n" + "".join(f"{mazes_lib.MAZES_DIR / n}.maze\n" for n in MAZES))
    cfg = dataclasses.replace(apply_preset("smoke"), algo=algo, seeds=tuple(seeds), curriculum=str(cur),
                              run_dir=str(d))
    (d / "config.json").write_text(cfg.to_json() + "\n")
    mazes = mazes_lib.load_curriculum(cur)
    rng = np.random.default_rng(0)
    with open(d / "metrics.jsonl", "w") as fh:
        it = 0
        for stage in range(stages):
            for _ in range(rows_per_stage):
                it += 1
                row = {"stage": stage, "maze": MAZES[stage], "iteration": it,
                       "env_steps": it * cfg.steps_per_iteration,
                       "episode/return": float(rng.normal(it, 1.0)),
                       "episode/return_per_seed": [float(v) for v in rng.normal(it, 1.0, S)],
                       "ppo/entropy": float("nan") if it == 3 else float(11 - 0.1 * it),
                       "train/learning_rate": 3e-4 * (1 - (it - 1) % rows_per_stage / rows_per_stage)}
                if algo != "baseline":
                    row["disc/disc_accuracy"] = float(rng.uniform(0.3, 1.0))
                if algo in ("sc", "de+sc"):
                    row["sc/rate"] = float(rng.uniform(0, 0.5))
                if steps_per_second and it % 2 == 0:  # two iterations per compiled call
                    row[STEPS_PER_SECOND] = sps_of(it)
                if maze_metrics:
                    for m, name in enumerate(MAZES):
                        row[f"{MAZE_METRIC_PREFIX}{name}/progress_per_step"] = (
                            maze_progress_of(it, m) if m <= stage else float("nan"))
                        row[f"{MAZE_METRIC_PREFIX}{name}/success"] = 0.1 * m if m <= stage else float("nan")
                if reward_terms:
                    for j, term in enumerate(REWARD_TERMS):
                        row[f"{REWARD_PREFIX}{term}"] = reward_term_of(it, j)
                    row[REWARD_PER_STEP] = sum(reward_term_of(it, j) for j in range(len(REWARD_TERMS)))
                fh.write(json.dumps(row) + "\n")  # NaN is written as NaN
    (d / "eval").mkdir()
    start = np.array([m.cell_center(m.start) for m in mazes])  # [n, 2]
    evals = []
    for stage in range(stages):
        steps = rng.normal(0.0, 0.4, (S, len(MAZES), N, T - 1, 2))
        steps[..., 0] += 0.8
        traj = np.concatenate([np.zeros((S, len(MAZES), N, 1, 2)), np.cumsum(steps, axis=3)], axis=3)
        traj = traj + start[None, :, None, None, :]
        ev = {k: rng.uniform(0, 1, (S, len(MAZES))) for k in
              ("sd_m", "nsd", "success_rate", "mean_return", "mean_length")}
        ev["sd_units"] = ev["sd_m"] / 2
        np.savez_compressed(d / "eval" / f"stage_{stage + 1}.npz", trajectories=traj, final_xy=traj[..., -1, :],
                            lengths=np.full((S, len(MAZES), N), 60), mazes=np.array(MAZES), **ev)
        evals.append(ev)
    write_results(d, MAZES, evals, cfg)
    return d


@pytest.fixture
def run_dir(tmp_path) -> Path:
    return write_run(tmp_path / "run")


def px(figsize) -> tuple[int, int]:
    """PIL (width, height) of a figure of `figsize` inches."""
    return int(round(figsize[0] * figures.DPI)), int(round(figsize[1] * figures.DPI))


def expected_figures(n_stages: int = 2) -> dict[str, tuple[int, int]]:
    n = len(MAZES)
    figs = {"trajectories_final.png": px(figures.traj_figsize(n)),
            "diversity.png": px(figures.DIVERSITY_FIGSIZE),
            "curves.png": px(figures.CURVES_FIGSIZE),
            "maze_curves.png": px(figures.MAZE_CURVES_FIGSIZE),
            "reward_curves.png": px(figures.REWARD_CURVES_FIGSIZE),
            "nsd_matrix.png": px(figures.nsd_figsize(n_stages, n))}
    for i in range(n_stages):
        figs[f"trajectories_stage_{i + 1}.png"] = px(figures.traj_figsize(min(i, n - 1) + 1))
    return figs


def test_figure_sizes_are_whole_pixels():
    assert px(figures.traj_figsize(2)) == (700, 425)
    assert px(figures.traj_figsize(7)) == (1400, 775)  # 4 columns, 2 rows
    assert px(figures.nsd_figsize(2, 2)) == (625, 250)
    for size in (figures.traj_figsize(5), figures.nsd_figsize(7, 7), figures.CURVES_FIGSIZE,
                 figures.MAZE_CURVES_FIGSIZE, figures.REWARD_CURVES_FIGSIZE):
        assert all(float(v * figures.DPI).is_integer() for v in size)


def test_report_writes_every_figure(run_dir):
    import matplotlib.image as mpimg

    path = report.make_report(run_dir)
    assert path == run_dir / "report.md"
    md = path.read_text()
    for name, (w, h) in expected_figures().items():
        f = run_dir / name
        assert f.is_file(), name
        with Image.open(f) as im:
            assert im.size == (w, h), name
        assert mpimg.imread(f).shape[:2] == (h, w), name
        assert f"]({name})" in md, f"report.md does not show {name}"
    # results.md is embedded, headings demoted below the report's own
    assert "Final shortened distance per maze" in md and "### Results: de+sc" in md
    assert "uses the final maze evaluations" in md and "not an empty-square rollout" in md
    assert md.startswith("# Report: de+sc")
    # stages count from 1, as in the console and the file names
    assert "(last: after stage 2, corner1)" in md
    assert "After stage 1 (line):" in md and "After stage 2 (corner1):" in md
    assert "| average NSD (final) |" in md and "(paper baseline 57.87%, CDAN 76.22%) |" in md


def test_out_dir_leaves_the_run_alone(run_dir, tmp_path):
    out = tmp_path / "elsewhere"
    path = report.make_report(run_dir, out_dir=out)
    assert path == out / "report.md"
    assert all((out / n).is_file() for n in expected_figures())
    assert not (run_dir / "report.md").exists() and not (run_dir / "curves.png").exists()


def test_baseline_panels_say_not_recorded(tmp_path):
    d = write_run(tmp_path / "base", algo="baseline")
    md = report.make_report(d).read_text()
    assert "discriminator accuracy: not recorded for this algo" in md
    assert "self-correction rate: not recorded for this algo" in md
    assert "env steps / s:" not in md  # recorded: not among the missing panels
    with Image.open(d / "curves.png") as im:
        assert im.size == px(figures.CURVES_FIGSIZE)


def test_steps_per_second_comes_from_metrics_jsonl(tmp_path, monkeypatch):
    d = write_run(tmp_path / "sps", algo="baseline")
    figs = _capture_figures(monkeypatch)
    md = report.make_report(d).read_text()
    assert "env steps / s:" not in md
    ax = next(a for a in figs["curves.png"].axes if a.get_title() == "env steps / s")
    line = ax.lines[0]  # one point per compiled call: iterations 2, 4, ..., 10
    per_iteration = apply_preset("smoke").steps_per_iteration
    np.testing.assert_array_equal(line.get_xdata(), [it * per_iteration for it in (2, 4, 6, 8, 10)])
    np.testing.assert_array_equal(line.get_ydata(), [1020.0, 1040.0, 1060.0, 1080.0, 1100.0])


def test_a_run_without_steps_per_second_still_reports(tmp_path, monkeypatch):
    """Run directories written before steps/s was logged to metrics.jsonl: that panel alone is empty."""
    d = write_run(tmp_path / "old", steps_per_second=False)
    figs = _capture_figures(monkeypatch)
    md = report.make_report(d).read_text()
    assert "Missing panels: env steps / s: not in metrics.jsonl (train/steps_per_second)." in md
    ax = next(a for a in figs["curves.png"].axes if a.get_title() == "env steps / s")
    assert not ax.lines and "predates" in " ".join(t.get_text() for t in ax.texts)
    assert all(a.lines for a in figs["curves.png"].axes if a.get_title() != "env steps / s")


def test_maze_curves_draw_each_maze_from_its_stage_on(tmp_path, monkeypatch):
    d = write_run(tmp_path / "mazes", algo="baseline")
    figs = _capture_figures(monkeypatch)
    report.make_report(d)
    ax = next(a for a in figs["maze_curves.png"].axes if a.get_title().startswith("progress toward the goal"))
    per_iteration = apply_preset("smoke").steps_per_iteration
    raw = [ln for ln in ax.lines if ln.get_linestyle() == "-"]  # 10 points: no moving mean, one line per maze
    assert [ln.get_label() for ln in raw] == list(MAZES)
    for m, ln in enumerate(raw):
        np.testing.assert_array_equal(ln.get_xdata(), [it * per_iteration for it in range(1, 11)])
        y = np.asarray(ln.get_ydata(), float)
        expect = [maze_progress_of(it, m) if (it - 1) // 5 >= m else np.nan for it in range(1, 11)]
        np.testing.assert_allclose(y, expect)  # corner1 a gap (NaN) through stage 1
    assert len([ln for ln in ax.lines if ln.get_linestyle() == "--"]) == 1  # one stage boundary


def test_reward_curves_draw_each_term_and_their_sum(tmp_path, monkeypatch):
    d = write_run(tmp_path / "rewards", algo="baseline")
    figs = _capture_figures(monkeypatch)
    report.make_report(d)
    axes = [a for a in figs["reward_curves.png"].axes if a.get_title()]
    keys = [f"{REWARD_PREFIX}{t}" for t in REWARD_TERMS] + [REWARD_PER_STEP]
    assert [a.get_title().rsplit("(", 1)[1].rstrip(")") for a in axes] == keys  # REWARD_TERMS' order, sum last
    per_iteration = apply_preset("smoke").steps_per_iteration
    for j, ax in enumerate(axes):
        raw = [ln for ln in ax.lines if ln.get_linestyle() == "-"]  # 10 points: no moving mean
        assert len(raw) == 1
        np.testing.assert_array_equal(raw[0].get_xdata(), [it * per_iteration for it in range(1, 11)])
        expect = [reward_term_of(it, j) if j < len(REWARD_TERMS) else
                  sum(reward_term_of(it, k) for k in range(len(REWARD_TERMS))) for it in range(1, 11)]
        np.testing.assert_allclose(np.asarray(raw[0].get_ydata(), float), expect)
        assert len([ln for ln in ax.lines if ln.get_linestyle() == "--"]) == 1  # one stage boundary


@pytest.mark.parametrize("missing, png, says", [
    ("maze_metrics", "maze_curves.png", "the run predates the per-maze metrics"),
    ("reward_terms", "reward_curves.png", "the run predates the reward terms")])
def test_a_run_without_a_curve_family_says_so(tmp_path, missing, png, says):
    """Run directories written before the per-maze curves (or the reward terms) were logged."""
    d = write_run(tmp_path / "old", **{missing: False})
    md = report.make_report(d).read_text()
    assert not (d / png).exists()
    assert says in md
    assert (d / "curves.png").is_file()


def test_partial_run(tmp_path):
    d = write_run(tmp_path / "partial", stages=1)
    md = report.make_report(d).read_text()
    assert "partial run" in md
    assert (d / "trajectories_stage_1.png").is_file() and not (d / "trajectories_stage_2.png").exists()
    for name, size in expected_figures(n_stages=1).items():
        with Image.open(d / name) as im:
            assert im.size == size, name


def test_diversity_npz_is_used_when_present(run_dir):
    rng = np.random.default_rng(1)
    np.savez(run_dir / "eval" / "diversity.npz",
             trajectories=np.cumsum(rng.normal(size=(S, 3, N, T, 2)), axis=3), labels=np.array(["a", "b", "c"]))
    md = report.make_report(run_dir).read_text()
    assert "empty square" in md and "eval/diversity.npz" in md
    assert "uses the final maze evaluations" not in md


def test_missing_pieces_are_named(run_dir, tmp_path):
    with pytest.raises(rundir.ReportError, match="does not exist"):
        report.make_report(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(rundir.ReportError, match="config.json"):
        report.make_report(empty)
    for f in (run_dir / "eval").iterdir():
        f.unlink()
    with pytest.raises(rundir.ReportError, match=r"eval/stage_\*\.npz"):
        report.make_report(run_dir)
    (run_dir / "eval").rmdir()
    with pytest.raises(rundir.ReportError, match=r"no eval/stage_\*\.npz \(run not finished a stage\?\)"):
        report.make_report(run_dir)


def test_truncated_npz_is_a_report_error(run_dir):
    p = run_dir / "eval" / "stage_2.npz"
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(rundir.ReportError, match="stage_2.npz"):
        report.make_report(run_dir)


def test_main_exit_codes(run_dir, tmp_path, capsys):
    assert report.main([str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("report: ") and "missing" in err and "Traceback" not in err
    assert report.main([str(run_dir), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "report.md").is_file()


def test_report_command_line(run_dir, tmp_path):
    """``python -m cdan_jax.analysis.report RUN_DIR --out DIR`` (the README's command) writes the report
    and says so in one line."""
    out = tmp_path / "cli"
    r = subprocess.run([sys.executable, "-m", "cdan_jax.analysis.report", str(run_dir), "--out", str(out)], cwd=REPO,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == f"wrote {out / 'report.md'}" and (out / "curves.png").is_file()


def test_video_without_gl_is_skipped(run_dir, monkeypatch, capsys):
    def no_gl(*args, **kwargs):
        raise RuntimeError("no OpenGL here")

    monkeypatch.setattr(video, "_make_renderer", no_gl)
    assert report.main([str(run_dir), "--video"]) == 0
    out = capsys.readouterr().out
    skip = [line for line in out.splitlines() if "video skipped" in line]
    assert len(skip) == 1 and "no OpenGL here" in skip[0]
    md = (run_dir / "report.md").read_text()
    assert "## Videos" in md and "Skipped: no working GL backend" in md
    assert not list(run_dir.glob("video_*.gif"))


def test_table1(tmp_path):
    from cdan_jax.run.table1 import write_table

    t1 = tmp_path / "table1"
    t1.mkdir()
    results = {}
    for algo in ("baseline", "de+sc"):
        d = write_run(t1 / algo.replace("+", "_"), algo=algo)
        results[algo] = json.loads((d / "results.json").read_text())
    write_table(t1, results)
    table_md = (t1 / "table1.md").read_text()
    for algo in results:  # each model's NSD matrix, through the one formatter: rows "1 (line)", "2 (corner1)"
        assert "\n".join(nsd_matrix_markdown(results[algo]["nsd_matrix"], MAZES)) in table_md
    assert "| 1 (line) |" in table_md and "| 0 |" not in table_md
    assert "(paper)" not in table_md  # the paper's rows are for Table 1's seven mazes only
    # a Table 1 directory given as RUN_DIR is recognised
    assert report.main([str(t1)]) == 0
    md = (t1 / "report.md").read_text()
    assert "](table1.png)" in md and "# Table 1" in md
    with Image.open(t1 / "table1.png") as im:
        assert im.size == px(figures.TABLE1_FIGSIZE)
    for sub in ("baseline", "de_sc"):
        assert f"]({sub}/report.md)" in md
        assert (t1 / sub / "report.md").is_file() and (t1 / sub / "curves.png").is_file()
    # a run report plus a Table 1 section, written elsewhere
    out = tmp_path / "combined"
    path = report.make_report(t1 / "de_sc", out_dir=out, table1_dir=t1)
    md = path.read_text()
    assert "# Report: de+sc" in md and "# Table 1" in md and (out / "table1.png").is_file()
    # without table1.json the numbers come from the models' results.json
    (t1 / "table1.json").unlink()
    t = rundir.load_table1(t1)
    assert list(t.models) == ["baseline", "de+sc"] and t.models["de+sc"]["sd_units_per_seed"].shape == (S, 2)
    assert t.paper == {}
    # and without table1.md the report writes the Table 1 rows itself
    (t1 / "table1.md").unlink()
    md = report.make_report(table1_dir=t1, out_dir=tmp_path / "bare").read_text()
    r = results["baseline"]
    sd = " | ".join(f"{r['final'][n]['sd_units']:.2f}" for n in MAZES)
    assert (f"| baseline | {sd} | {r['average_nsd_percent']:.2f} ± {r['average_nsd_percent_std']:.2f} | "
            f"{r['mean_return']:.2f} |") in md
    with pytest.raises(rundir.ReportError, match="neither table1.json"):
        rundir.load_table1(tmp_path / "combined")


@pytest.mark.skipif(os.environ.get("CDAN_SLOW_TESTS") != "1", reason="set CDAN_SLOW_TESTS=1 (trains the smoke preset)")
def test_real_smoke_run_and_video(tmp_path):
    run = tmp_path / "smoke"
    env = {**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    # 3 iterations per stage, 2 per compiled call: calls of 2 and 1 iterations
    r = subprocess.run([sys.executable, "train.py", "--preset", "smoke", "--run-dir", str(run),
                        "--stage-steps", "960"], cwd=REPO, env=env, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    n_stages = len(mazes_lib.load_curriculum())
    assert [r["iteration"] for r in rows] == list(range(1, 3 * n_stages + 1))
    # steps/s once per compiled call, in the row of its last iteration
    timed = [r["iteration"] for r in rows if STEPS_PER_SECOND in r]
    assert timed == [3 * s + k for s in range(n_stages) for k in (2, 3)], timed
    assert all(r[STEPS_PER_SECOND] > 0 for r in rows if STEPS_PER_SECOND in r)
    env["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "egl")
    r = subprocess.run([sys.executable, "-m", "cdan_jax.analysis.report", str(run), "--video"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    md = (run / "report.md").read_text()
    names = [m.name for m in mazes_lib.load_curriculum()]
    for i in range(len(names)):
        assert f"](trajectories_stage_{i + 1}.png)" in md
    if "video skipped" not in r.stdout:
        for n in names:
            with Image.open(run / f"video_{n}.gif") as im:
                assert im.n_frames > 1


VIDEO_SCRIPT = """
import sys
from pathlib import Path
from cdan_jax.algo.trainer import Trainer
from cdan_jax.analysis import report, video
from cdan_jax.config import TrainConfig

def fresh(run):  # a freshly initialised policy instead of a checkpoint
    t = Trainer(TrainConfig.from_dict(run.config))
    return t, t.init()

video._restore_state = fresh
print(report.make_report(Path(sys.argv[1]), video=True))
"""


@pytest.mark.skipif(os.environ.get("CDAN_SLOW_TESTS") != "1", reason="set CDAN_SLOW_TESTS=1 (compiles an MJX rollout)")
def test_video_renders_gifs(run_dir):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    r = subprocess.run([sys.executable, "-c", VIDEO_SCRIPT, str(run_dir)], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    if "video skipped: no working GL backend" in r.stdout:
        pytest.skip("no GL backend on this machine")
    md = (run_dir / "report.md").read_text()
    for n in MAZES:
        assert f"](video_{n}.gif)" in md
        with Image.open(run_dir / f"video_{n}.gif") as im:
            assert im.size == (320, 240) and im.n_frames > 10


def _capture_figures(monkeypatch) -> dict:
    figs = {}

    def save(fig, path):
        figs[Path(path).name] = fig
        fig.canvas.draw()  # lay out text so that extents are final
        return Path(path)

    monkeypatch.setattr(figures, "_save", save)
    return figs


def test_plot_fixes_labels_titles_and_no_return_before_an_episode(tmp_path, monkeypatch):
    d = write_run(tmp_path / "run", stages=1)
    rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    rows[0]["episode/count"] = 0  # no episode ended in the first iteration: the trainer reports 0
    rows[0]["episode/return"] = 0.0
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    figs = _capture_figures(monkeypatch)
    report.make_report(d)
    curves = figs["curves.png"]
    drawn = [ax for ax in curves.axes if ax.lines]
    assert drawn and all(ax.get_ylabel() for ax in drawn)
    ret_ax = curves.axes[0]
    assert np.isnan(ret_ax.lines[0].get_ydata()[0]) and np.isfinite(ret_ax.lines[0].get_ydata()[1])
    # stage names sit on an opaque box above the dashed stage lines
    names = [t for t in ret_ax.texts if t.get_text() in MAZES]
    assert names and all(t.get_bbox_patch() is not None and t.get_zorder() > 2 for t in names)
    # the one-panel figure of stage 1 keeps its whole title inside the image
    fig = figs["trajectories_stage_1.png"]
    box = fig._suptitle.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height


@pytest.mark.parametrize("seeds", [(3,), (5, 7)])
def test_labels_name_the_runs_seed_ids(tmp_path, monkeypatch, seeds):
    """A run of ``--seeds 3`` (or 5,7) labels its trajectories with seed 3 (5), the id of row 0 of the
    eval arrays, never "seed 0" (its index); the per-seed return curves are labelled by id too."""
    d = write_run(tmp_path / "run", seeds=seeds)
    assert rundir.load_run(d).seeds == list(seeds)
    figs = _capture_figures(monkeypatch)
    md = report.make_report(d).read_text()
    assert "seed 0" not in md
    final = md.split("## Trajectories of the final policy", 1)[1].split("##", 1)[0]
    want = f"seed {seeds[0]}" if len(seeds) == 1 else "seed 5 (the first of seeds 5, 7)"
    assert f"evaluation trajectories of {want} (torso" in final and f"seed {seeds[0]}'s NSD" in final
    stages = md.split("## Trajectories after each stage", 1)[1].split("##", 1)[0]
    assert f"the policy ({want}) is shown" in stages
    for name in ("trajectories_final.png", "trajectories_stage_1.png", "trajectories_stage_2.png"):
        title = figs[name]._suptitle.get_text().replace("\n", " ")
        assert f"seed {seeds[0]}," in title and "seed 0" not in title, (name, title)
    labels = [line.get_label() for line in figs["curves.png"].axes[0].lines]  # the return panel
    per_seed = [f"seed {s}" for s in seeds] if len(seeds) > 1 else []  # one seed: no thin lines
    assert [t for t in labels if t.startswith("seed ")] == per_seed
    # config.json without seeds (hand-edited or older): results.json's seeds, not a made-up 0
    cfg = json.loads((d / "config.json").read_text())
    del cfg["seeds"]
    (d / "config.json").write_text(json.dumps(cfg))
    assert rundir.load_run(d).seeds == list(seeds)


def test_run_dirs_with_0_based_stage_files_still_load(run_dir):
    for i in (1, 2):  # rename to the old layout: stage_0.npz, stage_1.npz
        (run_dir / "eval" / f"stage_{i}.npz").rename(run_dir / "eval" / f"stage_{i - 1}.npz.tmp")
    for p in (run_dir / "eval").glob("*.tmp"):
        p.rename(p.with_suffix(""))
    run = rundir.load_run(run_dir)
    assert [i for i, _ in run.stages] == [0, 1] and not any("partial" in n for n in run.notes)
