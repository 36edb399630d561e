"""What a run directory's files hold, shared by the writers (cdan_jax/run/: the loop, the result
files, the Table 1 driver) and the readers (cdan_jax/analysis/): the metrics.jsonl column names
that both sides name, and the one formatter of each text table (results.md, table1.md, report.md
and the console's stage-end line).

Table numbers come in as fractions (NSD 1.0 = at the goal cell's centre) and are shown in percent; SD is in
Table 1's 2 m units. A value that is missing or undefined (NaN, None) is shown as ``-``.
Stages count from 1, as everywhere a user sees them.
"""

from __future__ import annotations

import gzip
import json
import lzma
import math
import os
import zlib
from pathlib import Path
from typing import Sequence

import numpy as np

from cdan_jax.provenance import environment_stamp

__all__ = ["METRICS_FILE", "metrics_path", "read_metrics_text", "parse_metrics_rows", "EPISODE_KEYS",
           "MAZE_METRIC_PREFIX", "maze_curve_names", "REWARD_PREFIX", "REWARD_TERMS", "REWARD_PER_STEP",
           "STEPS_PER_SECOND", "TIMING_KEYS", "md_row", "md_header", "fmt", "fmt_interval", "nsd_matrix_markdown",
           "sd_row_markdown", "named_percents", "write_text_atomic", "save_npz_atomic", "ENVIRONMENT_FILE",
           "append_environment", "model_dir_name", "table1_row_dir", "table1_rows",
           "table1_misnamed"]


def model_dir_name(algo: str) -> str:
    """A model's directory in a Table 1 directory: its name with '+' as '_' (`de+sc` -> `de_sc`)."""
    return algo.replace("+", "_")


def table1_row_dir(directory: Path, name: str, algos: Sequence[str]) -> Path:
    """A Table 1 row's directory: a model's own (`de+sc` -> `de_sc/`), or the one it is named by."""
    return Path(directory) / (model_dir_name(name) if name in algos else name)


def table1_rows(directory: Path, algos: Sequence[str], needs: str = "results.json") -> dict[str, Path]:
    """The rows of a Table 1 directory, ``{row: subdirectory}``: each model of ``algos`` whose own
    directory (`model_dir_name`) holds ``needs``, in ``algos``' order, named by the model; then
    every other subdirectory that holds it, sorted, named by the directory (a run unpacked under its
    own row name, e.g. `de_sc_divrew/`, a `de+sc` run with another setting). The writer
    (`table1 --collect`) and the reader (`analysis.rundir.load_table1`) name rows by this alone."""
    directory = Path(directory)
    # a directory named like a model but not its directory (`de+sc/`) is no row: its name would be the
    # model's (`table1_misnamed` lists them, for the readers to say so)
    taken = {model_dir_name(a) for a in algos} | set(algos)
    rows = {a: table1_row_dir(directory, a, algos) for a in algos
            if (table1_row_dir(directory, a, algos) / needs).is_file()}
    if directory.is_dir():
        for sub in sorted(p for p in directory.iterdir() if p.is_dir()):
            if sub.name not in taken and (sub / needs).is_file():
                rows[sub.name] = sub
    return rows


def table1_misnamed(directory: Path, algos: Sequence[str], needs: str = "results.json") -> list[Path]:
    """The subdirectories that `table1_rows` leaves out although they hold ``needs``: named like a
    model but not its directory (`de+sc/`, where the model's is `de_sc/`)."""
    directory = Path(directory)
    return [directory / a for a in algos if model_dir_name(a) != a and (directory / a / needs).is_file()]


def write_text_atomic(path: Path, text: str) -> None:
    """``path`` replaced whole: written to ``<name>.tmp`` and renamed over it, so a kill mid-write
    leaves the old file (or none), never a truncated one that a resume would trust."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:  # the text as given: no newline translation
        fh.write(text)
    os.replace(tmp, path)


def save_npz_atomic(path: Path, **arrays) -> None:
    """`np.savez_compressed` to ``path`` the way `write_text_atomic` writes text. The temp file is
    written through a handle, since numpy appends ``.npz`` to a path that lacks it."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    os.replace(tmp, path)


# One line of JSON per process that trained in the run directory (its first start, then each resume):
# the device, versions, XLA flags, commit and command (`cdan_jax.provenance.environment_stamp`).
ENVIRONMENT_FILE = "environment.jsonl"


def append_environment(run_dir: Path, start: str) -> dict:
    """Appends this process's stamp, with ``start`` ("fresh" or "resume"), to run_dir/environment.jsonl
    and returns it. A line, appended: a kill mid-write costs at most this line, never an earlier one."""
    stamp = {"start": start, **environment_stamp()}
    with open(Path(run_dir) / ENVIRONMENT_FILE, "a") as fh:
        fh.write(json.dumps(stamp) + "\n")
    return stamp


# One line of JSON per training iteration. A run directory committed under benchmarks/results/ keeps
# it compressed (METRICS_FILE + ".xz", about a fourteenth of the size; ".gz", a tenth, in older
# commits: the working tree a GPU call sends is capped), and every reader takes any of the three.
METRICS_FILE = "metrics.jsonl"
# each compressed format: its opener, and the errors a stream cut short or corrupted raises (the
# order metrics_path tries; a .gz corrupted mid-stream raises zlib's own error)
_METRICS_OPENERS = {".xz": (lzma.open, (EOFError, lzma.LZMAError)),
                    ".gz": (gzip.open, (EOFError, gzip.BadGzipFile, zlib.error))}
_METRICS_NAMES = (METRICS_FILE, *(METRICS_FILE + suffix for suffix in _METRICS_OPENERS))


def metrics_path(run_dir: Path) -> Path | None:
    """run_dir/metrics.jsonl, else run_dir/metrics.jsonl.xz, else run_dir/metrics.jsonl.gz, else None."""
    for name in _METRICS_NAMES:
        if (Path(run_dir) / name).is_file():
            return Path(run_dir) / name
    return None


def read_metrics_text(run_dir: Path, strict: bool = False) -> str | None:
    """The text of run_dir's metrics file (plain, xz or gzip; see metrics_path), None without one.
    A compressed stream a kill cut short gives what it holds up to the cut. A corrupted one may
    decode to garbled lines before its error shows (deflate's check is at the end), so a reader that
    persists the text passes ``strict``: any error of the stream is then a ValueError naming the file."""
    path = metrics_path(run_dir)
    if path is None:
        return None
    if path.suffix not in _METRICS_OPENERS:
        return path.read_text()
    opener, broken = _METRICS_OPENERS[path.suffix]
    out = []
    with opener(path, "rt") as fh:
        try:
            for line in fh:
                out.append(line)
        except (*broken, UnicodeDecodeError) as e:
            if strict:
                raise ValueError(f"{path.name} is cut short or corrupt ({type(e).__name__}: {e})") from e
    return "".join(out)


def parse_metrics_rows(text: str) -> tuple[list[dict], int]:
    """(rows, skipped) of a metrics file's text: one dict per readable line, and how many non-blank
    lines were not a JSON object (a kill's half-written last line, say). The one parser of every
    reader (the report, the probe read-outs)."""
    rows, bad = [], 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)  # json accepts NaN / Infinity, which the loop writes
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(row, dict):
            rows.append(row)
        else:
            bad += 1
    return rows, bad


# metrics.jsonl: episode statistics of the training envs; NaN in an iteration in which no episode ended
EPISODE_KEYS = ("episode/return", "episode/success", "episode/fell")
# per-maze training curves, `maze/<name>/progress_per_step` and `maze/<name>/success`: NaN for a
# maze without steps (or ended episodes) in an iteration, averaged over the seeds that have one
MAZE_METRIC_PREFIX = "maze/"


def maze_curve_names(names: Sequence[str]) -> list[str]:
    """The ``<name>`` of each curriculum entry's ``maze/<name>/...`` curves: the maze's name, or
    ``<name>_<k>`` (k = its 1-based stage) for a maze the curriculum lists more than once."""
    names = list(names)
    return [f"{n}_{k + 1}" if names.count(n) > 1 else n for k, n in enumerate(names)]


# the env's reward terms (cdan_jax.env.cam), each in the step's metrics and in metrics.jsonl (mean per
# env step over the iteration's batch) as reward/<term>; they sum to the reward (env/reward_per_step)
REWARD_PREFIX = "reward/"
REWARD_TERMS = ("progress", "time", "ctrl", "contact", "goal", "healthy")
REWARD_PER_STEP = "env/reward_per_step"

# env steps per second of wall-clock time (all seeds) over one compiled call, in the row of the call's
# last iteration (its iterations share one timing). Run directories written before it have none.
STEPS_PER_SECOND = "train/steps_per_second"
TIMING_KEYS = (STEPS_PER_SECOND,)  # the columns that differ between two runs of one config


def md_row(cells: Sequence[str]) -> str:
    """One Markdown table row: ``| a | b |``."""
    return "| " + " | ".join(cells) + " |"


def md_header(columns: Sequence[str]) -> list[str]:
    """The header row and its separator."""
    return [md_row(columns), "|---" * len(columns) + "|"]


def fmt(value, digits: int, scale: float = 1.0) -> str:
    """``value * scale`` with ``digits`` decimals, or ``-`` for None / NaN / inf."""
    if value is None or not math.isfinite(float(value)):
        return "-"
    return f"{float(value) * scale:.{digits}f}"


def fmt_interval(value, ci, digits: int) -> str:
    """``"12.34 ± 5.67"``: `fmt` of the value, then its 95% interval where there is one (None: one
    seed, or no per-seed values)."""
    return fmt(value, digits) + ("" if ci is None or fmt(value, digits) == "-" else f" ± {float(ci):.{digits}f}")


def nsd_matrix_markdown(nsd_matrix, maze_names: Sequence[str], stages: Sequence[int] | None = None) -> list[str]:
    """NSD[after stage, maze] as a Markdown table in percent (one decimal), last column the row's
    mean over the mazes that have a value.

    ``nsd_matrix``: [n_rows, n_mazes] fractions (None allowed); ``stages``: the 1-based stage after
    which each row was evaluated (default 1..n_rows). A row is labelled ``"<stage> (<maze trained
    in it>)"``.
    """
    mat = np.array([[np.nan if v is None else float(v) for v in row] for row in nsd_matrix], float)
    mat = mat.reshape(-1, len(maze_names))
    stages = list(range(1, mat.shape[0] + 1)) if stages is None else list(stages)
    lines = md_header(["after stage", *maze_names, "avg"])
    for s, row in zip(stages, mat):
        trained = maze_names[s - 1] if 1 <= s <= len(maze_names) else ""
        avg = float(np.mean(row[np.isfinite(row)])) if np.isfinite(row).any() else None
        lines.append(md_row([f"{s} ({trained})", *(fmt(v, 1, 100) for v in row), fmt(avg, 1, 100)]))
    return lines


def sd_row_markdown(label: str, sd_units: Sequence, *tail: str) -> str:
    """A row in Table 1's layout: the label, SD per maze (2 m units, two decimals), then ``tail``
    (already formatted: % NSD, reward, ...)."""
    return md_row([label, *(fmt(v, 2) for v in sd_units), *tail])


def named_percents(names: Sequence[str], fractions, skip_undefined: bool = False) -> str:
    """``"line 12.3, corner1 4.5"``: each name with its value in percent (one decimal). With
    ``skip_undefined`` NaN / None entries are left out (forgetting of a maze not yet trained)."""
    parts = []
    for n, v in zip(names, fractions):
        text = fmt(v, 1, 100)
        if text == "-" and skip_undefined:
            continue
        parts.append(f"{n} {text}")
    return ", ".join(parts)
