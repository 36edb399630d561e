"""The host side of a run: curriculum loop, logging, evaluation, checkpoints, resume, result files.

The run directory holds:
  config.json       the resolved TrainConfig
  metrics.jsonl     one line per training iteration (mean over seeds, plus per-seed returns); the last
                    iteration of each compiled call also has its env steps/s (runfiles.STEPS_PER_SECOND)
  events.*          TensorBoard scalars (tensorboardX): the same numbers, for TensorBoard only
  eval/stage_<i>.npz   evaluation after stage i (i = 1, 2, ...): per-seed per-maze SD/NSD/success/return and
                       the x-y trajectories the report draws
  results.json / results.csv / results.md   NSD[stage, maze], final per-maze numbers,
                       average NSD, forgetting, zero-shot transfer (Table 1's layout)
  checkpoints/      orbax checkpoints (every `checkpoint_every` iterations and each stage end)
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from cdan_jax import runfiles
from cdan_jax.config import ConfigError, TrainConfig
from cdan_jax.paper import BASELINE_NSD_PERCENT
from cdan_jax.runfiles import EPISODE_KEYS, STEPS_PER_SECOND


def default_run_dir(config: TrainConfig) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{config.algo.replace('+', '')}-{config.preset or 'custom'}"


def check_run_dir(run_dir: Path, *, overwrite: bool = False, resume: bool = False) -> None:
    """Refuses a run directory that cannot be used (ConfigError, one line), before anything is
    created or compiled: train.py, table1 and `prepare_run_dir` all ask here.

    A new run needs a missing or empty directory below a writable one; ``overwrite`` accepts a
    used one (`prepare_run_dir` empties it); ``resume`` needs a run directory (its config.json).
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"--run-dir {run_dir} is a file, not a directory")
    parent = run_dir
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"--run-dir {run_dir}: {parent} is a file, not a directory")
    if parent.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--run-dir {run_dir}: {parent} is not writable")
    if resume:
        if not run_dir.is_dir():
            raise ConfigError(f"--resume {run_dir}: no such run directory")
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"--resume {run_dir}: no config.json there (not a run directory)")
    elif run_dir.is_dir() and any(run_dir.iterdir()) and not overwrite:
        raise ConfigError(f"run directory {run_dir} exists; pass --overwrite to replace it, or continue it "
                          f"with: python train.py --resume {run_dir}")


def prepare_run_dir(run_dir: Path, overwrite: bool, resume: bool) -> None:
    """`check_run_dir`, then creates the directory (emptied first with ``overwrite``)."""
    check_run_dir(run_dir, overwrite=overwrite, resume=resume)
    if overwrite and not resume and run_dir.is_dir():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)


# ---------------------------------------------------------------------- checkpoints
class CheckpointError(RuntimeError):
    """No checkpoint of a run directory could be restored."""


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200] if text else ''}"


class _QuietLogs:
    """Silences absl / orbax logging (and with it their tracebacks) around a restore attempt."""

    NAMES = ("absl", "orbax", "orbax.checkpoint")

    def __enter__(self):
        import logging

        self._saved = [(logging.getLogger(n), logging.getLogger(n).level) for n in self.NAMES]
        for lg, _ in self._saved:
            lg.setLevel(logging.CRITICAL + 1)
        return self

    def __exit__(self, *exc):
        for lg, level in self._saved:
            lg.setLevel(level)
        return False


def _drop_closed_loop_errors() -> None:
    """Before restore attempts that may fail: when orbax's read of a truncated checkpoint fails,
    tensorstore's callbacks for the reads still in flight try to post to orbax's event loop, which
    the failure closed, and each "RuntimeError: Event loop is closed" goes to
    ``sys.unraisablehook`` (hundreds of traceback lines on stderr; seen in CI). Drop exactly
    those; every other unraisable exception still reaches the previous hook."""
    previous = sys.unraisablehook
    if getattr(previous, "_cdan_drops_closed_loop", False):
        return

    def hook(u):
        if isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed":
            return
        previous(u)

    hook._cdan_drops_closed_loop = True
    sys.unraisablehook = hook
    import logging

    logging.getLogger("asyncio").addFilter(_drop_failed_restore_futures)


def _from_checkpoint_io(exc: BaseException | None) -> bool:
    """Whether an exception was raised in orbax / tensorstore code, or is the closed-loop error."""
    if exc is None:
        return False
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return True
    tb = exc.__traceback__
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if "orbax" in name or "tensorstore" in name:
            return True
        tb = tb.tb_next
    return False


def _drop_failed_restore_futures(record) -> bool:
    """asyncio logs "Future exception was never retrieved" when a future of the failed restore's
    in-flight reads is garbage-collected, possibly long after the restore (seen once in the fault
    tests). Drop exactly those records whose exception came from orbax / tensorstore."""
    if not str(record.msg).startswith("Future exception was never retrieved"):
        return True
    exc = record.exc_info[1] if record.exc_info else None
    return not _from_checkpoint_io(exc)


def _weak_like(template_leaf, x):
    """`x` with the weak type of `template_leaf`: orbax restores every array strongly typed, and a
    weak-typed leaf that comes back strong would give the jitted step a new signature (a second
    compile on resume)."""
    if not getattr(template_leaf, "weak_type", False) or getattr(x, "weak_type", True):
        return x
    try:
        from jax._src.lax import lax as _lax  # no public API sets the weak type

        return _lax._convert_element_type(x, np.dtype(x.dtype), weak_type=True)
    except Exception:  # a later jax: one more compile, nothing worse
        return x


class Checkpoints:
    """orbax CheckpointManager: the TrainState pytree plus a JSON of host progress.

    orbax writes each checkpoint into a temporary directory and renames it when
    complete, so a process killed mid-save leaves the previous checkpoint intact; the
    leftover temporary directory is removed the next time the manager opens. orbax
    lists finalized steps (`all_steps`) but does not verify their contents, so
    `restore_newest_good` tries them newest first.
    """

    def __init__(self, directory: Path, max_to_keep: int = 2):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(directory).resolve()
        self._saves = 0
        with _QuietLogs():
            self.manager = ocp.CheckpointManager(
                self.directory,
                options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                     cleanup_tmp_directories=True),
                item_names=("state", "progress"))

    @staticmethod
    def _flat(state) -> dict:
        # orbax refuses zero-size arrays (mjx.Data has several, e.g. `act`): save the
        # non-empty leaves by position; restore fills the empty ones from the template.
        return {f"leaf_{i:05d}": x for i, x in enumerate(jax.tree.leaves(state)) if x.size > 0}

    def save(self, state, progress: dict) -> None:
        """Saves as the next checkpoint number (progress says where in the curriculum it is)."""
        ocp = self._ocp
        latest = self.manager.latest_step()
        step = 0 if latest is None else latest + 1
        self._saves += 1
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(self._flat(state)), progress=ocp.args.JsonSave(progress)), force=True)
        # fault injection for the tests: SIGKILL while this save is still being written
        if os.environ.get("CDAN_FAULT_KILL_IN_SAVE") == str(self._saves):
            import signal

            os.kill(os.getpid(), signal.SIGKILL)
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def path(self, step: int) -> Path:
        return self.directory / str(step)

    def restore(self, step: int, template):
        """Restores into the structure of `template` (a fresh `trainer.init()`, or its
        `jax.eval_shape`: empty leaves are then made as zeros)."""
        import jax.numpy as jnp

        ocp = self._ocp
        leaves, treedef = jax.tree.flatten(template)
        abstract = {k: jax.ShapeDtypeStruct(x.shape, x.dtype) for k, x in self._flat(template).items()}
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), progress=ocp.args.JsonRestore()))
        saved, progress = out["state"], out["progress"]
        if not isinstance(progress, dict) or not {"stage", "stage_iteration", "iteration", "evals"} <= set(progress):
            raise CheckpointError("its progress record lacks stage / iteration")
        restored = []
        for i, x in enumerate(leaves):
            y = saved.get(f"leaf_{i:05d}")
            if y is None:
                y = x if isinstance(x, jax.Array) else jnp.zeros(x.shape, x.dtype)
            elif getattr(y, "committed", False):
                # orbax places arrays on a device explicitly ("committed"), a fresh init does not; the
                # jitted step would otherwise lower to another program (sharding annotations): a compile
                # that the persistent cache of a fresh run cannot serve. Multi-device runs re-place the state.
                y = jax.device_put(np.asarray(y))
            restored.append(_weak_like(x, y))
        return jax.tree.unflatten(treedef, restored), progress

    def restore_newest_good(self, template, log: Callable[[str], None] = print, set_aside: bool = True):
        """(state, progress, step) of the newest checkpoint that restores, or None if there is none.

        A checkpoint that fails to restore (truncated or corrupt files) is named in one line and
        moved to ``checkpoints.corrupt/`` next to the checkpoint directory (so that it neither
        shadows nor, through max_to_keep, deletes the good ones), and the previous one is tried.
        """
        _drop_closed_loop_errors()
        for step in reversed(self.steps()):
            try:
                with _QuietLogs():
                    state, progress = self.restore(step, template)
                return state, progress, step
            except Exception as e:  # anything orbax / tensorstore / json raise for bad files
                older = [s for s in self.steps() if s < step]
                log(f"checkpoint {self.path(step)} is unreadable ({_first_line(e)}); "
                    + (f"falling back to checkpoint {older[-1]}" if older else "no older checkpoint"))
                if set_aside:
                    self._set_aside(step)
        return None

    def _set_aside(self, step: int) -> None:
        aside = self.directory.parent / (self.directory.name + ".corrupt")
        aside.mkdir(exist_ok=True)
        target = aside / str(step)
        n = 1
        while target.exists():
            target, n = aside / f"{step}.{n}", n + 1
        shutil.move(str(self.path(step)), str(target))
        self.manager.reload()

    def close(self):
        self.manager.close()


# ---------------------------------------------------------------------- results
def continual_metrics(nsd_matrix: np.ndarray) -> dict:
    """From NSD[stage, maze] (fractions, stage = after training stage i):
    final per-maze NSD, average NSD, forgetting per maze (best NSD before the last stage minus
    final) and zero-shot transfer (NSD on maze i just before stage i; NaN for maze 0)."""
    n_stages, n_mazes = nsd_matrix.shape
    final = nsd_matrix[-1]
    forgetting = np.full(n_mazes, np.nan)
    zero_shot = np.full(n_mazes, np.nan)
    for m in range(n_mazes):
        seen = [s for s in range(min(n_stages - 1, n_mazes)) if s >= m]  # stages after maze m was trained
        if seen:
            forgetting[m] = np.max(nsd_matrix[seen, m]) - final[m]
        if 1 <= m <= n_stages:
            zero_shot[m] = nsd_matrix[m - 1, m]
    return {"final_nsd": final, "average_nsd": float(np.mean(final)), "forgetting": forgetting,
            "zero_shot": zero_shot}


def _f(x):
    return None if x is None or (isinstance(x, float) and np.isnan(x)) else float(x)


def ci95_half_width(values) -> float:
    """Half-width of the 95% Student-t interval of the mean over seeds (NaN for one seed)."""
    v = np.asarray(values, np.float64)
    if v.size < 2:
        return float("nan")
    from scipy import stats

    return float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size))


def write_results(run_dir: Path, maze_names, evals: list[dict], config: TrainConfig) -> dict:
    """results.json / .csv / .md from the per-stage evaluations (each a dict of [S, n_mazes] arrays)."""
    nsd = np.stack([e["nsd"] for e in evals])  # [stages, S, mazes]
    nsd_mean = nsd.mean(axis=1)
    cm = continual_metrics(nsd_mean)
    per_seed_avg = nsd[-1].mean(axis=-1)  # [S]
    last = evals[-1]
    res = {
        "algo": config.algo, "seeds": list(config.seeds), "mazes": list(maze_names),
        "stages_done": len(evals),
        "nsd_matrix": nsd_mean.tolist(), "nsd_matrix_per_seed": nsd.transpose(1, 0, 2).tolist(),
        "final": {name: {"sd_m": float(last["sd_m"][:, i].mean()), "sd_units": float(last["sd_units"][:, i].mean()),
                         "nsd": float(last["nsd"][:, i].mean()), "nsd_std_over_seeds": float(last["nsd"][:, i].std()),
                         "success_rate": float(last["success_rate"][:, i].mean()),
                         "mean_return": float(last["mean_return"][:, i].mean())}
                  for i, name in enumerate(maze_names)},
        "average_nsd_percent": 100 * cm["average_nsd"],
        "average_nsd_percent_per_seed": (100 * per_seed_avg).tolist(),
        "average_nsd_percent_std": float(100 * per_seed_avg.std()),
        "average_nsd_percent_ci95": _f(ci95_half_width(100 * per_seed_avg)),
        "average_forgetting_percent": _f(100 * np.nanmean(cm["forgetting"])) if np.any(~np.isnan(cm["forgetting"])) else None,
        "mean_return": float(last["mean_return"].mean()),
        "forgetting": {n: _f(v) for n, v in zip(maze_names, cm["forgetting"])},
        "zero_shot_transfer": {n: _f(v) for n, v in zip(maze_names, cm["zero_shot"])},
        "paper_baseline_nsd_percent": BASELINE_NSD_PERCENT,
    }
    if "nsd_sampled" in last:  # the authors' evaluation: sampled actions
        sampled_seed_avg = np.stack([e["nsd_sampled"] for e in evals])[-1].mean(axis=-1)  # [S]
        res["average_nsd_sampled_percent"] = float(100 * sampled_seed_avg.mean())
        res["average_nsd_sampled_percent_per_seed"] = (100 * sampled_seed_avg).tolist()
        res["average_nsd_sampled_percent_ci95"] = _f(ci95_half_width(100 * sampled_seed_avg))
        res["nsd_sampled_matrix"] = np.stack([e["nsd_sampled"] for e in evals]).mean(axis=1).tolist()
    (run_dir / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    with open(run_dir / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["after_stage"] + list(maze_names) + ["average"])
        for s, row in enumerate(nsd_mean, start=1):  # stages count from 1, as the console does
            w.writerow([s] + [f"{v:.4f}" for v in row] + [f"{row.mean():.4f}"])
    sd_row = runfiles.sd_row_markdown(
        f"{config.algo} (SD, 2 m units)", [res["final"][n]["sd_units"] for n in maze_names],
        f"{res['average_nsd_percent']:.2f} ± {res['average_nsd_percent_std']:.2f}", f"{res['mean_return']:.2f}")
    lines = [f"# Results: {config.algo}, seeds {list(config.seeds)}", "", "Final shortened distance per maze (Table 1 layout):", "",
             *runfiles.md_header(["model", *maze_names, "% NSD", "reward"]), sd_row, "",
             "NSD[stage, maze] (%, mean over seeds; row = after training stage):", "",
             *runfiles.nsd_matrix_markdown(nsd_mean, maze_names)]
    ci = res["average_nsd_percent_ci95"]
    lines += ["", f"Average NSD {res['average_nsd_percent']:.2f}%" + (f" ± {ci:.2f} (95% interval over {len(config.seeds)} seeds)" if ci is not None else " (one seed: no interval)")
              + (f"; with sampled actions {res['average_nsd_sampled_percent']:.2f}%" if "average_nsd_sampled_percent" in res else "") + "."]
    lines += ["", "Forgetting (best NSD before the end minus final, %): "
              + runfiles.named_percents(maze_names, cm["forgetting"], skip_undefined=True),
              "Zero-shot transfer (NSD on maze i just before stage i, %): "
              + runfiles.named_percents(maze_names, cm["zero_shot"], skip_undefined=True), ""]
    (run_dir / "results.md").write_text("\n".join(lines))
    return res


# ---------------------------------------------------------------------- the loop
class TrainingInterrupted(Exception):
    """Ctrl-C (SIGINT) stopped the run at a host sync after saving a checkpoint; the message is
    the one line to print."""


class _StopOnSigint:
    """The first SIGINT sets a flag that the loop checks at each host sync; a second one
    raises KeyboardInterrupt as usual."""

    def __init__(self, log):
        self.log, self.requested, self._old = log, False, None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.log("Ctrl-C: stopping at the next host sync to save a checkpoint (Ctrl-C again aborts without saving)")

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        import signal

        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def _mask_episode_metrics(m: dict) -> dict:
    """The trainer reports 0 for episode statistics of an iteration in which no episode ended;
    make those NaN (per seed and iteration) so that logs and curves show a gap, not a 0."""
    if "episode/count" not in m:
        return m
    none_ended = np.asarray(m["episode/count"]) == 0
    m = dict(m)
    for k in EPISODE_KEYS:
        if k in m:
            m[k] = np.where(none_ended, np.nan, np.asarray(m[k], float))
    return m


def _truncate_metrics(path: Path, iteration: int) -> int:
    """Keeps the metrics.jsonl rows up to `iteration` (a resumed run redoes the rest); returns how many
    rows were dropped. Unreadable lines (a half-written last line) are dropped too."""
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            ok = isinstance(row, dict) and int(row.get("iteration", 0)) <= iteration
        except (ValueError, TypeError):
            ok = False
        if ok:
            kept.append(line)
        elif line.strip():
            dropped += 1
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(k + "\n" for k in kept))
    os.replace(tmp, path)
    return dropped


def run_training(config: TrainConfig, run_dir: Path, *, resume: bool = False, overwrite: bool = False,
                 log: Callable[[str], None] = print, stop_after_iterations: int | None = None) -> dict | None:
    """Trains the curriculum; returns the results dict (None if stopped early on purpose).

    ``stop_after_iterations`` ends the process-level loop after that many iterations
    in this call (tests use it to simulate a killed run; a checkpoint is written first).
    Ctrl-C stops at the next host sync, saves a checkpoint and raises TrainingInterrupted.
    Stages are numbered from 1 wherever a user sees them (console, files, metrics).
    """
    from cdan_jax.trainer import Trainer

    run_dir = Path(run_dir)
    if resume:
        saved = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
        config = dataclasses.replace(saved, run_dir=str(run_dir))
    # several hosts (train.py --distributed): every process computes, process 0 writes files
    main_process = jax.process_index() == 0
    if not main_process:
        log = lambda s: None  # noqa: E731
    trainer = Trainer(config)  # builds the env; compiles nothing, so bad settings fail before the run dir
    names = [m.name for m in trainer.maze_list]
    if main_process:
        prepare_run_dir(run_dir, overwrite=overwrite, resume=resume)
        (run_dir / "config.json").write_text(config.to_json() + "\n")
    ckpt = Checkpoints(run_dir / "checkpoints")

    progress = {"stage": 0, "stage_iteration": 0, "iteration": 0, "evals": []}
    state = None
    if resume:
        found = ckpt.restore_newest_good(jax.eval_shape(trainer.init), log=log)
        if found is None:
            log(f"no checkpoint in {run_dir / 'checkpoints'} to resume from: starting from scratch")
        else:
            state, progress, step = found
            if trainer.num_devices > 1:
                state = jax.device_put(state, trainer.state_shardings(state))
            log(f"resumed {run_dir} from checkpoint {step}: stage {progress['stage'] + 1}/{trainer.num_stages} "
                f"iteration {progress['stage_iteration']}/{config.iterations_per_stage}")
        if main_process:
            dropped = _truncate_metrics(run_dir / "metrics.jsonl", progress["iteration"])
            if dropped:
                log(f"metrics.jsonl: dropped {dropped} row(s) after iteration {progress['iteration']} (redone now)")
    if state is None:
        state = trainer.init()
    tb = None
    if main_process:
        try:
            from tensorboardX import SummaryWriter

            # purge_step: TensorBoard drops the events of the redone iterations
            purge = progress["iteration"] * config.steps_per_iteration + 1 if resume else None
            tb = SummaryWriter(str(run_dir), purge_step=purge)
        except Exception as e:  # tensorboardX is optional at run time
            log(f"tensorboard disabled: {e}")

    evals = [{k: np.asarray(v) for k, v in e.items()} for e in progress["evals"]]
    S = len(config.seeds)
    iters, K = config.iterations_per_stage, config.iterations_per_call
    total_iters = iters * trainer.num_stages
    eval_key = jax.random.PRNGKey(10_000 + config.seeds[0])
    metrics_file = open(run_dir / "metrics.jsonl" if main_process else os.devnull, "a")
    train_seconds, train_iters = 0.0, 0  # compiled calls only: the compile is left out of steps/s and ETA
    done_here = 0
    last_nsd = evals[-1]["nsd"].mean() * 100 if evals else None
    step_fn = None
    eval_compiled = False
    stop = _StopOnSigint(log)

    def interrupted(where: str):
        ckpt.save(state, progress)
        return TrainingInterrupted(f"interrupted {where}: checkpoint saved; resume with: "
                                   f"python train.py --resume {run_dir}")

    try:
        with stop:
            while progress["stage"] < trainer.num_stages:
                stage, it = progress["stage"], progress["stage_iteration"]
                while it < iters:
                    active = min(K, iters - it)
                    data = trainer.stage_data(stage, it, active)
                    if step_fn is None:
                        log(f"compiling the training step ({S} seed(s), {config.num_envs} envs; "
                            f"10-60 s on a CPU)...")
                        t0 = time.time()
                        try:  # ahead of time, so that the compile is timed apart from the first call
                            step_fn = trainer.run_chunk.lower(state, data).compile()
                        except Exception:
                            step_fn = trainer.run_chunk
                        log(f"compiled in {time.time() - t0:.1f} s")
                    t0 = time.time()
                    try:
                        state, m = step_fn(state, data)
                    except TypeError as e:  # an input signature the ahead-of-time program does not take
                        log(f"recompiling the training step (new input signature: {_first_line(e)})")
                        step_fn = trainer.run_chunk
                        state, m = step_fn(state, data)
                    m = _mask_episode_metrics(jax.device_get(m))
                    dt = time.time() - t0
                    sps = active * config.steps_per_iteration * S / max(dt, 1e-9)
                    for j in range(active):
                        g = progress["iteration"] + j + 1
                        row = {"stage": stage + 1, "maze": names[stage], "iteration": g,
                               "env_steps": g * config.steps_per_iteration}
                        for k, v in m.items():
                            col = np.asarray(v[:, j], float)
                            if k in EPISODE_KEYS:  # mean over the seeds in which an episode ended
                                row[k] = float(np.nanmean(col)) if np.isfinite(col).any() else float("nan")
                            else:
                                row[k] = float(np.mean(col))
                        row["episode/return_per_seed"] = [float(x) for x in m["episode/return"][:, j]]  # NaN: none ended
                        if j == active - 1:  # one timing per compiled call: its iterations share it
                            row[STEPS_PER_SECOND] = sps
                        metrics_file.write(json.dumps(row) + "\n")
                        if tb is not None:
                            for k, v in row.items():
                                # an iteration without a finished episode has no return: no event for it
                                if isinstance(v, float) and not (k in EPISODE_KEYS and np.isnan(v)):
                                    tb.add_scalar(k, v, row["env_steps"])
                    it += active
                    progress["iteration"] += active
                    progress["stage_iteration"] = it
                    done_here += active
                    train_seconds += dt
                    train_iters += active
                    eta = (total_iters - progress["iteration"]) * train_seconds / max(train_iters, 1)
                    ret = m["episode/return"][:, active - 1]
                    ret_txt = f"{np.nanmean(ret):.2f}" if np.isfinite(ret).any() else "- (no episode ended yet)"
                    nsd_txt = f" last NSD {last_nsd:.1f}%" if last_nsd is not None else ""
                    eta_txt = f"{eta:.0f} s" if eta < 120 else f"{eta / 60:.1f} min"
                    log(f"stage {stage + 1}/{trainer.num_stages} ({names[stage]}) it {it}/{iters} "
                        f"steps {progress['iteration'] * config.steps_per_iteration:,} "
                        f"{sps:,.0f} steps/s return {ret_txt}{nsd_txt} ETA {eta_txt} (training)")
                    metrics_file.flush()
                    periodic = it < iters and progress["iteration"] % config.checkpoint_every < active
                    stopping = stop_after_iterations is not None and done_here >= stop_after_iterations
                    if stop.requested and it < iters:
                        raise interrupted(f"at stage {stage + 1} iteration {it}/{iters}")
                    if periodic or stopping:
                        ckpt.save(state, progress)
                    if stopping:
                        return None
                # ---- stage end: evaluate every maze, checkpoint
                if not eval_compiled:
                    log(f"compiling the evaluation ({config.eval_episodes} episodes per maze) and evaluating...")
                    eval_compiled = True
                ev = jax.device_get(trainer.evaluate(state, jax.random.fold_in(eval_key, stage)))
                ev_d = {k: np.asarray(getattr(ev, k)) for k in
                        ("sd_m", "sd_units", "nsd", "success_rate", "mean_return", "mean_length")}
                if config.eval_sampled:  # the authors evaluate with sampled actions: report both
                    evs = jax.device_get(trainer.evaluate(state, jax.random.fold_in(eval_key, 100 + stage), sampled=True))
                    ev_d.update(nsd_sampled=np.asarray(evs.nsd), success_rate_sampled=np.asarray(evs.success_rate))
                if main_process:
                    (run_dir / "eval").mkdir(exist_ok=True)
                    np.savez_compressed(run_dir / "eval" / f"stage_{stage + 1}.npz",
                                        trajectories=np.asarray(ev.trajectories), final_xy=np.asarray(ev.final_xy),
                                        lengths=np.asarray(ev.lengths), mazes=np.array(names), **ev_d)
                evals.append(ev_d)
                last_nsd = ev_d["nsd"].mean() * 100
                log(f"stage {stage + 1} ({names[stage]}) done: NSD per maze "
                    + runfiles.named_percents(names, ev_d["nsd"].mean(0)) + f"; average {last_nsd:.1f}%"
                    + (f" (sampled actions {100 * ev_d['nsd_sampled'].mean():.1f}%)" if "nsd_sampled" in ev_d else ""))
                progress = {"stage": stage + 1, "stage_iteration": 0, "iteration": progress["iteration"],
                            "evals": [{k: v.tolist() for k, v in e.items()} for e in evals]}
                if main_process:
                    write_results(run_dir, names, evals, config)
                ckpt.save(state, progress)
                if stop.requested and progress["stage"] < trainer.num_stages:
                    raise TrainingInterrupted(f"interrupted after stage {stage + 1}: checkpoint saved; resume with: "
                                              f"python train.py --resume {run_dir}")
    finally:
        metrics_file.close()
        if tb is not None:
            tb.close()
        ckpt.close()
    if config.diversity_episodes > 0 and not (run_dir / "eval" / "diversity.npz").exists():
        # the paper's diversity plot: every context in one open room
        dv = jax.device_get(trainer.diversity(state, jax.random.fold_in(eval_key, 999), config.diversity_episodes))
        if main_process:
            np.savez_compressed(run_dir / "eval" / "diversity.npz", trajectories=np.asarray(dv.trajectories),
                                labels=np.array(names), room=np.array(names[trainer.open_room_index()]))
    if not main_process:
        return None
    res = json.loads((run_dir / "results.json").read_text())
    log(f"finished: average NSD {res['average_nsd_percent']:.2f}% (paper baseline {BASELINE_NSD_PERCENT}%)")
    return res
