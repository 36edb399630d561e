"""One model's run directory from several runs that differ only in their seeds.

A Table 1 model is normally one run with its seeds vmapped in one program. Where that cannot run
(XLA:CPU stalled for good on the first iteration of 3 vmapped seeds at the `paper-cpu` preset:
README, "XLA:CPU stalls"), or where seeds were trained one at a time, this joins the finished
runs into one directory that Table 1 (`table1 --collect`) and the report read like a vmapped
run's:

  OUT/config.json         the common config, ``seeds`` the runs' seeds in the order given
  OUT/eval/stage_<i>.npz   each stage's evaluation arrays concatenated on their leading [S] axis
  OUT/eval/diversity.npz   the same, when every run has one
  OUT/results.{json,csv,md} from `write_results`, exactly as the trainer writes them
  OUT/merged_from.json    the source directories, their seeds and each one's config.json hash

The runs' training curves (metrics.jsonl) stay in their own directories: a merged run has none.

    python -m cdan_jax.run.table1 --merge-seeds runs/de_s0 runs/de_s1 runs/de_s2 --out runs/table1
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from cdan_jax.analysis import rundir
from cdan_jax.config import ConfigError, TrainConfig
from cdan_jax.run.results import SAMPLED_RESULT_KEYS, STAGE_RESULT_KEYS, write_results

# the config fields allowed to differ between the runs of one merged model (stall_timeout_s only says
# when a run gives up, never what it computes)
PER_RUN_FIELDS = ("seeds", "run_dir", "stall_timeout_s")
# the eval files' arrays that are not per seed: the maze names of eval/stage_<i>.npz (mazes) and of
# eval/diversity.npz (labels); 0-d arrays (diversity.npz's room) are shared too
SHARED_ARRAYS = ("mazes", "labels")


def _stage_files(run_dir: Path) -> list[Path]:
    """eval/stage_<i>.npz in stage order; refuses a run with a stage missing in between, which
    the merge would otherwise pair with another run's stage by position."""
    found = rundir.stage_files(run_dir / "eval")
    for want, (i, _) in enumerate(found):
        if i != want:
            raise ConfigError(f"{run_dir}: eval/ lacks stage {want + 1}'s evaluation (stage_{want + 1}.npz)")
    return [p for _, p in found]


def _load(path: Path) -> dict[str, np.ndarray]:
    """Every array of an eval file; the report's reader, so a truncated file is the same one-line error."""
    return rundir.load_npz(path, ())


def _concat(parts: list[dict[str, np.ndarray]], where: str) -> dict[str, np.ndarray]:
    """The arrays of several runs' copies of one file: per-seed arrays joined on axis 0, shared ones
    checked equal."""
    keys = set(parts[0])
    if any(set(p) != keys for p in parts):
        raise ConfigError(f"{where}: the runs' files hold different arrays")
    out = {}
    for k in sorted(keys):
        if k in SHARED_ARRAYS or parts[0][k].ndim == 0:
            if any(not np.array_equal(p[k], parts[0][k]) for p in parts):
                raise ConfigError(f"{where}: array {k!r} differs between the runs")
            out[k] = parts[0][k]
        else:
            out[k] = np.concatenate([p[k] for p in parts], axis=0)
    return out


def merge_seed_runs(run_dirs, out_dir) -> dict:
    """Joins finished runs of one model into ``out_dir``; returns its results.json dict.

    Refuses (ConfigError, one line) runs whose configs differ in anything but PER_RUN_FIELDS
    (``seeds``, ``run_dir``, ``stall_timeout_s``), that share a seed, that finished different
    numbers of stages, that stopped before the last stage or lack a stage's evaluation in
    between, or an ``out_dir`` that already holds a run.
    """
    dirs = [Path(d) for d in run_dirs]
    out = Path(out_dir)
    if len(dirs) < 2:
        raise ConfigError("--merge-seeds needs two or more run directories")
    cfgs = []
    for d in dirs:
        if not (d / "config.json").is_file():
            raise ConfigError(f"{d}: no config.json (not a run directory)")
        cfgs.append(TrainConfig.from_dict(json.loads((d / "config.json").read_text())))
    common = [{k: v for k, v in c.to_dict().items() if k not in PER_RUN_FIELDS} for c in cfgs]
    for d, c in zip(dirs[1:], common[1:]):
        diff = sorted(k for k in set(c) | set(common[0]) if c.get(k) != common[0].get(k))
        if diff:
            raise ConfigError(f"{d} differs from {dirs[0]} in {', '.join(diff)}: not one model's seeds")
    seeds = tuple(s for c in cfgs for s in c.seeds)
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"the runs share a seed (seeds {list(seeds)})")
    files = [_stage_files(d) for d in dirs]
    counts = {len(f) for f in files}
    if len(counts) != 1 or 0 in counts:
        raise ConfigError("the runs finished different numbers of stages (or none): "
                          + ", ".join(f"{d}: {len(f)}" for d, f in zip(dirs, files)))
    with np.load(files[0][-1]) as last:
        n_stages = len(last["mazes"])  # the curriculum's mazes: one stage each
    if len(files[0]) != n_stages:
        raise ConfigError(f"the runs stopped after stage {len(files[0])} of {n_stages}: --merge-seeds joins "
                          "finished runs (resume them first: python train.py --resume RUN_DIR)")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out} is not empty")
    (out / "eval").mkdir(parents=True, exist_ok=True)
    evals = []
    for i, stage in enumerate(zip(*files), start=1):
        arrays = _concat([_load(p) for p in stage], f"stage {i}")
        np.savez_compressed(out / "eval" / f"stage_{i}.npz", **arrays)
        evals.append({k: arrays[k] for k in STAGE_RESULT_KEYS + SAMPLED_RESULT_KEYS if k in arrays})
    names = [str(n) for n in arrays["mazes"].tolist()]  # the last stage's, as the trainer's results use
    if all((d / "eval" / "diversity.npz").is_file() for d in dirs):
        arrays = _concat([_load(d / "eval" / "diversity.npz") for d in dirs], "diversity.npz")
        np.savez_compressed(out / "eval" / "diversity.npz", **arrays)
    merged = cfgs[0].replace(seeds=seeds, run_dir=str(out))
    (out / "config.json").write_text(merged.to_json() + "\n")
    res = write_results(out, names, evals, merged)
    (out / "merged_from.json").write_text(json.dumps([
        {"run_dir": str(d), "seeds": list(c.seeds),
         "config_sha256": hashlib.sha256((d / "config.json").read_bytes()).hexdigest()}
        for d, c in zip(dirs, cfgs)], indent=2) + "\n")
    return res
