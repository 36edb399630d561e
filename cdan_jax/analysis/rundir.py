"""Loading a run directory (train.py --run-dir) or a Table 1 directory for the report.

Everything comes from the files the run wrote: config.json, eval/stage_<i>.npz (per stage: per-seed
per-maze NSD / SD / success and the evaluation trajectories), metrics.jsonl (one row per training
iteration, steps/s included since runfiles.STEPS_PER_SECOND), results.json / results.md and
eval/diversity.npz when present. A missing piece the report cannot do without is a `ReportError`
naming it; a missing optional one is a line in ``notes``.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from cdan_jax import paper, runfiles
from cdan_jax.config import ALGOS
from cdan_jax.env import mazes as mazes_lib

__all__ = ["ReportError", "RunData", "load_run", "Table1Data", "load_table1", "looks_like_table1",
           "stage_files", "CELL_SIZE", "ALGO_ORDER"]

CELL_SIZE = 4.0  # metres per maze cell: EnvConfig's default, for a config.json without env.cell_size
ALGO_ORDER = ALGOS  # Table 1's order, config's one list of the models
EVAL_KEYS = ("nsd", "success_rate", "trajectories", "final_xy")


class ReportError(ValueError):
    """A run (or Table 1) directory lacks something the report needs; one line naming it."""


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
        """The run's seed ids in the order of the eval arrays' [S] axis: config.json's ``seeds``, else
        results.json's, else [0]."""
        seeds = self.config.get("seeds") or (self.results or {}).get("seeds")
        return list(seeds) if seeds else [0]

    @property
    def shown_seed(self):
        """The seed id of row 0 of the [S] axis: the seed the trajectory figures and the video show
        (a run of ``--seeds 3`` shows seed 3, not "seed 0")."""
        return self.seeds[0]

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


def _read_json(path: Path, hint: str = "") -> dict:
    """A JSON file's contents; a ReportError (plus ``hint``) when it is not valid JSON, e.g. a
    file half-written by a killed run."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ReportError(f"{path} is not valid JSON ({e}){hint}") from None


def load_npz(path: Path, required: Sequence[str]) -> dict:
    """Every array of an npz file; a ReportError when unreadable or lacking one of ``required``."""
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
    cur_path = mazes_lib.curriculum_file(cur)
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


def _read_metrics(text: str, notes: list[str]) -> list[dict]:
    rows, bad = runfiles.parse_metrics_rows(text)
    if bad:
        notes.append(f"metrics.jsonl: skipped {bad} unreadable line(s)")
    return rows


def stage_files(eval_dir: Path) -> list[tuple[int, Path]]:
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
    if not (run_dir / "config.json").is_file():
        raise ReportError(f"{run_dir} has no config.json (not a run directory)")
    config = _read_json(run_dir / "config.json")
    files = stage_files(run_dir / "eval")
    if not files:
        raise ReportError(f"{run_dir} has no eval/stage_*.npz (run not finished a stage?)")
    notes: list[str] = []
    stages = [(i, load_npz(p, EVAL_KEYS)) for i, p in files]
    last = stages[-1][1]
    n_mazes = last["nsd"].shape[-1]
    if "mazes" in last:
        names = [str(n) for n in last["mazes"].tolist()]
    else:
        names = []
    if len(names) != n_mazes:
        raise ReportError(f"{files[-1][1]} has no maze names for its {n_mazes} mazes (array 'mazes')")
    for i, ev in stages:
        if ev["nsd"].shape[-1] != n_mazes:
            raise ReportError(f"{dict(files)[i]} has {ev['nsd'].shape[-1]} mazes, "
                              f"the last stage {n_mazes}")
    mazes = _resolve_mazes(names, config, run_dir)
    metrics = []
    text = runfiles.read_metrics_text(run_dir)  # metrics.jsonl, or its .gz in a committed run
    if text is not None:
        metrics = _read_metrics(text, notes)
    else:
        notes.append("no metrics.jsonl: the training curves are empty")
    results = results_md = None
    if (run_dir / "results.json").is_file():
        results = _read_json(run_dir / "results.json",
                             f"; the run's last stage end rewrites it (train.py --resume {run_dir}), "
                             f"or delete it to report from eval/stage_*.npz")
    else:
        notes.append("no results.json: numbers are taken from eval/stage_*.npz")
    if (run_dir / "results.md").is_file():
        results_md = (run_dir / "results.md").read_text()
    diversity = None
    if (run_dir / "eval" / "diversity.npz").is_file():
        try:
            diversity = load_npz(run_dir / "eval" / "diversity.npz", ("trajectories",))
        except ReportError as e:
            notes.append(f"{e}; the diversity plot uses the maze evaluations")
    done = [i for i, _ in stages]
    if done != list(range(n_mazes)):
        notes.append(f"partial run: evaluations after stage(s) {', '.join(str(i + 1) for i in done)} of "
                     f"{n_mazes}; figures show what exists")
    cell = float(config.get("env", config).get("cell_size", CELL_SIZE))  # env settings: nested, or flat (older runs)
    return RunData(run_dir=run_dir, config=config, maze_names=names, mazes=mazes, stages=stages,
                   metrics=metrics, results=results, results_md=results_md, diversity=diversity,
                   notes=notes, cell_size=cell)


@dataclasses.dataclass
class Table1Data:
    """What the report reads from a Table 1 directory (cdan_jax.run.table1 --out)."""

    directory: Path
    maze_names: list[str]
    models: dict[str, dict]  # row (a model, or a directory's name: runfiles.table1_rows) -> {algo, sd_units,
    #   nsd_percent, nsd_percent_per_seed, nsd_percent_std, reward, sd_units_per_seed ([S, n] or None), subdir}
    paper: dict[str, dict]  # algo -> {sd_units, nsd_percent, reward}: the paper's rows ({} for other mazes)
    table_md: str | None
    notes: list[str]


def algo_key(a: str) -> tuple:
    """Sort key: the four models in Table 1's order, any other name after them."""
    return (ALGO_ORDER.index(a) if a in ALGO_ORDER else len(ALGO_ORDER), a)


def looks_like_table1(d: Path) -> bool:
    """A directory of model run directories (or with a table1.json), not a run directory itself."""
    if not d.is_dir() or (d / "config.json").is_file():
        return False
    return (d / "table1.json").is_file() or any((s / "config.json").is_file() for s in d.iterdir() if s.is_dir())


def load_table1(directory) -> Table1Data:
    """Reads table1.json (else each model's results.json) and each model's final per-seed SD."""
    d = Path(directory)
    if not d.is_dir():
        raise ReportError(f"Table 1 directory {d} does not exist")
    notes: list[str] = []
    # rows as table1 --collect names them: a model's own directory by the model, any other by its name
    # (keyed by config.json's algo instead, a `de_sc_divrew/` beside `de_sc/` would stand for de+sc)
    subdirs: dict[str, Path] = runfiles.table1_rows(d, ALGO_ORDER, needs="config.json")
    notes += [f"{p} is named like the model, not its directory ({runfiles.model_dir_name(p.name)}/): no row"
              for p in runfiles.table1_misnamed(d, ALGO_ORDER, needs="config.json")]
    models: dict[str, dict] = {}
    names: list[str] = []
    paper_rows: dict[str, dict] = {}
    if (d / "table1.json").is_file():
        payload = _read_json(d / "table1.json")
        names = list(payload.get("mazes", []))
        paper_rows = dict(payload.get("paper") or {})
        for algo, m in (payload.get("models") or {}).items():
            models[algo] = {k: m.get(k) for k in ("sd_units", "nsd_percent", "nsd_percent_per_seed",
                                                   "nsd_percent_std", "reward")}
            models[algo]["algo"] = m.get("algo", algo)
    else:
        notes.append("no table1.json: numbers gathered from each model's results.json")
        for algo, sub in subdirs.items():
            if not (sub / "results.json").is_file():
                notes.append(f"{sub} has no results.json (model not finished a stage?)")
                continue
            r = _read_json(sub / "results.json")
            names = names or list(r["mazes"])
            models[algo] = {"algo": r.get("algo", algo), "sd_units": [r["final"][n]["sd_units"] for n in r["mazes"]],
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
            files = stage_files(sub / "eval")
            if files:
                try:
                    sd = load_npz(files[-1][1], ("sd_units",))["sd_units"]
                    if sd.ndim == 2 and sd.shape[1] == len(names):
                        m["sd_units_per_seed"] = np.asarray(sd, float)
                except ReportError as e:
                    notes.append(str(e))
    models = dict(sorted(models.items(), key=lambda kv: algo_key(kv[0])))
    table_md = (d / "table1.md").read_text() if (d / "table1.md").is_file() else None
    return Table1Data(directory=d, maze_names=names, models=models, paper=paper_rows, table_md=table_md, notes=notes)
