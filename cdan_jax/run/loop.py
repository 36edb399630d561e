"""The curriculum loop of a run (`run_training`): stages, logging, evaluation, Ctrl-C, resume.

Checkpoints are `cdan_jax.run.checkpoints`, the result files `cdan_jax.run.results`, the run
directory's check and creation `cdan_jax.run.directory`.

The run directory holds:
  config.json       the resolved TrainConfig
  metrics.jsonl     one line per training iteration (mean over seeds, plus per-seed returns and, with
                    several seeds, the PPO, discriminator and fall/goal metrics per seed: `iteration_row`);
                    the last iteration of each compiled call also has its env steps/s
                    (runfiles.STEPS_PER_SECOND)
  events.*          TensorBoard scalars (tensorboardX): the same seed means, for TensorBoard only
  eval/stage_<i>.npz   evaluation after stage i (i = 1, 2, ...): per-seed per-maze SD/NSD/success/return and
                       the x-y trajectories the report draws
  results.json / results.csv / results.md   NSD[stage, maze], final per-maze numbers,
                       average NSD, forgetting, zero-shot transfer (Table 1's layout)
  checkpoints/      orbax checkpoints (every `checkpoint_every` iterations and each stage end)
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from cdan_jax import runfiles
from cdan_jax.config import RESUME_MAY_CHANGE, ConfigError, TrainConfig
from cdan_jax.paper import BASELINE_NSD_PERCENT
from cdan_jax.run.checkpoints import Checkpoints, first_line
from cdan_jax.run.directory import lock_run_dir, prepare_run_dir
from cdan_jax.run.results import SAMPLED_RESULT_KEYS, STAGE_RESULT_KEYS, write_results
from cdan_jax.runfiles import EPISODE_KEYS, MAZE_METRIC_PREFIX, STEPS_PER_SECOND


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


def _gappy(key: str) -> bool:
    """A metric that is NaN by design where it has no value: episode statistics of an iteration in
    which no episode ended, and the per-maze curves of a maze with no envs yet."""
    return key in EPISODE_KEYS or key.startswith(MAZE_METRIC_PREFIX)


# metrics whose per-seed values each row of a several-seed run also keeps, under "per_seed": the
# seed means alone cannot show which seeds a setting moves (results/cdan_probes, forty-third session)
PER_SEED_PREFIXES = ("ppo/", "disc/")
PER_SEED_KEYS = frozenset({"episode/fell", "episode/success", "env/progress_per_step", "train/policy_log_std"})


def _per_seed(key: str) -> bool:
    return key.startswith(PER_SEED_PREFIXES) or key in PER_SEED_KEYS


def iteration_row(m: dict, j: int, head: dict) -> dict:
    """The metrics.jsonl row of iteration ``j`` of one compiled call: ``head`` (stage, maze,
    iteration, env steps), then each metric's mean over the seeds (``m[k]``: [S, iterations]; a
    gappy one, `_gappy`, over the seeds that have a value, NaN where none has), the per-seed
    returns (``episode/return_per_seed`` [S], NaN for a seed with no episode ended) and, with S > 1,
    ``per_seed``: {k: [S]} for the metrics of `PER_SEED_PREFIXES` and `PER_SEED_KEYS`, at 7
    significant digits (float32's; the file stays small and compresses)."""
    row, per_seed = dict(head), {}
    several = np.shape(m["episode/return"])[0] > 1
    for k, v in m.items():
        col = np.asarray(v[:, j], float)
        if _gappy(k):  # mean over the seeds that have a value
            row[k] = float(np.nanmean(col)) if np.isfinite(col).any() else float("nan")
        else:
            row[k] = float(np.mean(col))
        if several and _per_seed(k):
            per_seed[k] = [float(f"{x:.7g}") for x in col]
    row["episode/return_per_seed"] = [float(x) for x in m["episode/return"][:, j]]  # NaN: none ended
    if several:
        row["per_seed"] = per_seed
    return row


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


def _restore_compressed_metrics(run_dir: Path) -> str | None:
    """On a resume that trains: where metrics.jsonl is missing but a compressed copy is there (a run
    directory as it is committed, `runfiles.METRICS_FILE`'s note), its text becomes metrics.jsonl
    again, so that the resumed rows follow the history instead of starting a plain log that every
    reader would prefer to it. The compressed file is left as it was (shorter than the plain log
    once the run goes on). One that is cut short or corrupt is not restored: its text cannot be
    trusted to the end (`runfiles.read_metrics_text`'s ``strict``). Returns the line to log, None
    where there was nothing to do."""
    plain = Path(run_dir) / runfiles.METRICS_FILE
    found = runfiles.metrics_path(run_dir)
    if plain.is_file() or found is None:
        return None
    try:
        text = runfiles.read_metrics_text(run_dir, strict=True)
    except ValueError as e:
        return (f"warning: {e}: not restored; this resume starts a new {runfiles.METRICS_FILE} "
                f"without the earlier rows ({found.name} is left as it was)")
    runfiles.write_text_atomic(plain, text)
    return (f"{runfiles.METRICS_FILE}: restored from {found.name} (this resume appends to it; {found.name} is "
            f"left as it was: compress {runfiles.METRICS_FILE} again to commit the run)")


def _truncate_metrics(path: Path, iteration: int) -> tuple[int, set[int] | None]:
    """Keeps the metrics.jsonl rows up to `iteration` (a resumed run redoes the rest); returns how many
    rows were dropped, and the iterations of the rows kept (None without the file), which
    `_metrics_gap` takes instead of reading the file again. Unreadable lines (a half-written last
    line) are dropped too."""
    if not path.is_file():
        return 0, None
    kept, dropped, have = [], 0, set()
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            ok = isinstance(row, dict) and int(row.get("iteration", 0)) <= iteration
        except (ValueError, TypeError):
            ok = False
        if ok:
            kept.append(line)
            if "iteration" in row:
                have.add(int(row["iteration"]))
        elif line.strip():
            dropped += 1
    runfiles.write_text_atomic(path, "".join(k + "\n" for k in kept))
    return dropped, have


def _metrics_gap(path: Path, iteration: int, have: set[int] | None = None) -> str | None:
    """On resume, after `_truncate_metrics`: the warning line when metrics.jsonl lacks rows of the
    `iteration` iterations the checkpoint has trained (the file deleted, or cut short), else None.
    `have`: the iterations `_truncate_metrics` kept in the plain file; without it the file is read.
    Without the plain file, the compressed one a finished run keeps is read (`runfiles.metrics_path`).
    The resume goes on: the checkpoints are the run, and the log may have been deleted on purpose;
    but the history is lost, and the run's curves would start late without a word."""
    if iteration <= 0:
        return None
    found = runfiles.metrics_path(path.parent)  # the plain log first, as every reader takes it
    if found is None:
        return (f"warning: {path.name} is missing: iterations 1-{iteration} of this run are not in it (its "
                f"checkpoint has trained {iteration}); the run goes on from the checkpoint without them")
    if have is None or found != path:
        have = set()
        for line in runfiles.read_metrics_text(found.parent).splitlines():
            try:
                have.add(int(json.loads(line)["iteration"]))
            except (ValueError, TypeError, KeyError):  # not a row (`_truncate_metrics` kept only rows)
                pass
    path = found
    missing = [g for g in range(1, iteration + 1) if g not in have]
    if not missing:
        return None
    spans, start = [], missing[0]  # runs of consecutive iterations: "1-3, 5"
    for a, b in zip(missing, missing[1:] + [None]):
        if b != a + 1:
            spans.append(f"{start}-{a}" if a > start else str(a))
            start = b
    shown = ", ".join(spans[:4]) + (", ..." if len(spans) > 4 else "")
    return (f"warning: {path.name} lacks iterations {shown} of this run ({len(missing)} of the {iteration} its "
            "checkpoint has trained); the run goes on from the checkpoint without them")


def _refuse_a_resume_without_checkpoints(run_dir: Path, steps: list[int]) -> None:
    """A resume of a directory that holds results but no checkpoint at all (a `table1
    --merge-seeds` run, or one copied without its checkpoints, as the committed runs are) would
    start from scratch and replace them: ConfigError. A run killed before its first checkpoint has
    no results, and one whose checkpoints are all corrupt still has the files, so both go on as
    before (from scratch). ``steps``: the run's checkpoints (`Checkpoints.steps`)."""
    if (run_dir / "results.json").is_file() and not steps:
        raise ConfigError(f"--resume {run_dir}: it holds results but no checkpoint to resume from (a merged run, or "
                          "one copied without its checkpoints); resuming would start from scratch and replace "
                          "them: train anew in another --run-dir, or with --overwrite")


def _record_start(run_dir: Path, config: TrainConfig, start: str) -> None:
    """Writes the run's config.json and appends this start ("fresh" or "resume") to environment.jsonl."""
    # replaced whole: a kill in a resume's rewrite must not leave the directory without its config
    runfiles.write_text_atomic(run_dir / "config.json", config.to_json() + "\n")
    # where this process runs: a resume may land on another card, versions or XLA flags, and on a
    # GPU the flags decide whether the run is bit-repeatable (benchmarks/results/determinism/)
    runfiles.append_environment(run_dir, start)


def _edited_since(trained: dict, now: dict, step: int) -> str:
    """One line naming what differs between the config and mazes a checkpoint was trained with
    and the run directory's config.json and curriculum now."""
    a, b = trained.get("config", {}), now["config"]
    diffs = [f"{k} {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    if trained.get("mazes") != now["mazes"]:
        diffs.append(f"mazes {trained.get('mazes')} -> {now['mazes']}")
    elif "layouts" in trained and trained["layouts"] != now["layouts"]:  # same names, a file edited in place
        diffs += [f"maze {name}'s layout" for name, x, y in zip(now["mazes"], trained["layouts"], now["layouts"]) if x != y]
    return (f"checkpoint {step} was trained with another config or curriculum than the run's config.json and "
            f"curriculum file now ({'; '.join(diffs)}): put them back as they were, or start a new run "
            "in another --run-dir")


def _drop_outputs_after(run_dir: Path, stages_done: int, num_stages: int) -> list[str]:
    """On resume: removes the evaluation files a later point of the run wrote than the checkpoint
    it goes on from (``eval/stage_<i>.npz`` for i > `stages_done`, ``eval/diversity.npz`` unless
    every stage is done) and the results files if they count other stages; the resumed run writes
    them again. Without this, a resume from an older checkpoint (the newest corrupt) or from
    scratch (none left) kept the abandoned attempt's files: the report read them as stages done,
    and the diversity rollout, skipped where its file exists, was never redone. Returns the
    names removed."""
    from cdan_jax.analysis.rundir import stage_files

    eval_dir = run_dir / "eval"
    gone = [p for i, p in stage_files(eval_dir) if i >= stages_done] if eval_dir.is_dir() else []
    if stages_done < num_stages and (eval_dir / "diversity.npz").is_file():
        gone.append(eval_dir / "diversity.npz")
    results = run_dir / "results.json"
    try:
        stale = results.is_file() and json.loads(results.read_text()).get("stages_done") != stages_done
    except ValueError:  # unreadable: the next stage end rewrites it
        stale = True
    if stale:
        gone += [run_dir / f"results.{ext}" for ext in ("json", "csv", "md") if (run_dir / f"results.{ext}").is_file()]
    for p in gone:
        p.unlink()
    return [str(p.relative_to(run_dir)) for p in gone]


# EX_TEMPFAIL: a stalled run ended by the watchdog; the checkpoints stand, `--resume` goes on
STALL_EXIT_CODE = 75


class StallWatchdog:
    """Ends the process when ``beat()`` has not been called for ``timeout_s`` seconds.

    A stall of XLA's executor (README, "XLA:CPU stalls") blocks the main thread inside a compiled
    call, where neither Ctrl-C's handler nor a Python timeout can run; a daemon thread can still
    write the message and exit. ``on_stall(message)`` is called once; the default writes it to
    stderr and calls ``os._exit(STALL_EXIT_CODE)``, with no cleanup (the main thread is stuck).
    ``timeout_s <= 0`` watches nothing.
    """

    def __init__(self, timeout_s: float, what: Callable[[], str], on_stall: Callable[[str], None] | None = None,
                 poll_s: float | None = None):
        self.timeout_s = float(timeout_s)
        self._what = what  # where the run is, for the message
        self._on_stall = on_stall or self._exit
        self._poll_s = poll_s if poll_s is not None else min(10.0, max(self.timeout_s / 20, 0.01))
        self._last = time.monotonic()
        self._done = threading.Event()
        self._thread = None
        if self.timeout_s > 0:
            self._thread = threading.Thread(target=self._watch, name="stall-watchdog", daemon=True)
            self._thread.start()

    def beat(self):
        self._last = time.monotonic()

    def close(self):
        self._done.set()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _watch(self):
        while not self._done.wait(self._poll_s):
            idle = time.monotonic() - self._last
            if idle >= self.timeout_s:
                self._on_stall(f"no progress for {idle:.0f} s (--stall-timeout-s {self.timeout_s:g}) at "
                               f"{self._what()}: ending the run (exit code {STALL_EXIT_CODE}). The checkpoints "
                               "stand: `python train.py --resume RUN_DIR` goes on from the newest; on a CPU with "
                               "3+ vmapped seeds see README, 'XLA:CPU stalls'")
                return

    @staticmethod
    def _exit(message: str):
        sys.stderr.write(message + "\n")
        sys.stderr.flush()
        os._exit(STALL_EXIT_CODE)


def stall_where(progress: dict, num_stages: int, run_dir) -> str:
    """Where the run is, for the watchdog's message: a stage's iteration, or the diversity
    evaluation that follows the last stage."""
    if progress["stage"] >= num_stages:
        return f"the diversity evaluation after stage {num_stages} of {run_dir}"
    return f"stage {progress['stage'] + 1} iteration {progress['stage_iteration']} of {run_dir}"


def cpu_stall_hint(backend: str, n_seeds: int, stall_timeout_s: float = 0.0) -> str | None:
    """The line printed after the compile where XLA:CPU has stalled before: 3 or more vmapped seeds
    on the CPU backend (README, "XLA:CPU stalls"); None elsewhere."""
    if backend != "cpu" or n_seeds < 3:
        return None
    end = (f"the run ends by itself after {stall_timeout_s:g} s without progress (--stall-timeout-s)"
           if stall_timeout_s > 0 else "stop it")
    return (f"note: with {n_seeds} vmapped seeds XLA:CPU has stalled for good on the first iteration here "
            f"(0% CPU; README, 'XLA:CPU stalls'). If no progress line comes, {end}; then train one seed per "
            "run and join them with: python -m cdan_jax.run.table1 --merge-seeds")


def restore_evals(saved: list[dict]) -> list[dict[str, np.ndarray]]:
    """A checkpoint's ``progress["evals"]`` (per stage, result key -> nested lists) -> the arrays
    the live run held: float32, as every result key is. `np.asarray` alone gives float64, which
    `write_results`' `np.stack` would carry into results.json, off an uninterrupted run's from
    about the 8th digit."""
    return [{k: np.asarray(v, np.float32) for k, v in e.items()} for e in saved]


def run_training(config: TrainConfig, run_dir: Path, *, resume: bool = False, overwrite: bool = False,
                 log: Callable[[str], None] = print, stop_after_iterations: int | None = None) -> dict | None:
    """Trains the curriculum; returns the results dict (None if stopped early on purpose).

    ``stop_after_iterations`` ends the process-level loop after that many iterations
    in this call (tests use it to simulate a killed run; a checkpoint is written first).
    Ctrl-C stops at the next host sync, saves a checkpoint and raises TrainingInterrupted.
    Stages are numbered from 1 wherever a user sees them (console, files, metrics).
    """
    held: list = []  # the run directory's lock, once `_run_training` has made the directory
    try:
        return _run_training(config, run_dir, resume=resume, overwrite=overwrite, log=log,
                             stop_after_iterations=stop_after_iterations, held=held)
    finally:
        for fh in held:  # released however the run ends, so the same process may resume it
            fh.close()


def _run_training(config: TrainConfig, run_dir: Path, *, resume: bool, overwrite: bool,
                  log: Callable[[str], None], stop_after_iterations: int | None, held: list) -> dict | None:
    from cdan_jax.algo.trainer import Trainer

    run_dir = Path(run_dir)
    if resume:  # the saved run, but for how it executes (RESUME_MAY_CHANGE: taken from ``config``)
        saved = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
        config = dataclasses.replace(saved, run_dir=str(run_dir),
                                     **{k: getattr(config, k) for k in RESUME_MAY_CHANGE})
    # several hosts (train.py --distributed): every process computes, process 0 writes files
    main_process = jax.process_index() == 0
    if not main_process:
        log = lambda s: None  # noqa: E731
    trainer = Trainer(config)  # builds the env; compiles nothing, so bad settings fail before the run dir
    names = [m.name for m in trainer.maze_list]
    if main_process:
        prepare_run_dir(run_dir, overwrite=overwrite, resume=resume)
        held.append(lock_run_dir(run_dir))  # before anything in it is written or cut back
        if not resume:  # a resume records its start once its checkpoint checks pass (below)
            _record_start(run_dir, config, "fresh")
    # what a checkpoint was trained with: a resume refuses a config.json or curriculum edited since
    # the layouts too: a maze file edited in place keeps its name (checkpoints before 2026-12-25's
    # second record have names only, and are compared by what they recorded)
    run_meta = json.loads(json.dumps({"config": {k: v for k, v in config.to_dict().items()
                                                 if k not in RESUME_MAY_CHANGE + ("run_dir",)}, "mazes": names,
                                      "layouts": [m.to_text() for m in trainer.maze_list]}))
    ckpt = Checkpoints(run_dir / "checkpoints", meta=run_meta)

    progress = {"stage": 0, "stage_iteration": 0, "iteration": 0, "evals": []}
    state = None
    if resume:
        _refuse_a_resume_without_checkpoints(run_dir, ckpt.steps())
        found = ckpt.restore_newest_good(jax.eval_shape(trainer.init), log=log)
        if found is None:
            log(f"no checkpoint in {run_dir / 'checkpoints'} to resume from: starting from scratch")
        else:
            state, progress, step = found
            trained = progress.pop("run", None)  # None: a checkpoint from before this record
            if trained is not None and trained != {k: v for k, v in run_meta.items() if k in trained}:
                raise ConfigError(f"--resume {run_dir}: " + _edited_since(trained, run_meta, step))
            if trainer.num_devices > 1:
                state = jax.device_put(state, trainer.state_shardings(state))
            if progress["stage"] >= trainer.num_stages:  # the last checkpoint is the finished run's
                log(f"resumed {run_dir} from checkpoint {step}: all {trainer.num_stages} stages are done; "
                    "nothing to train, the saved results stand")
            else:
                log(f"resumed {run_dir} from checkpoint {step}: stage {progress['stage'] + 1}/{trainer.num_stages} "
                    f"iteration {progress['stage_iteration']}/{config.iterations_per_stage}")
        if main_process:
            # after the refusals above (another state layout, a config or curriculum edited since):
            # a start that is refused did not run, and leaves config.json and environment.jsonl as they were
            _record_start(run_dir, config, "resume")
            # a finished run trains nothing: its compressed log is read where it is (`_metrics_gap`)
            restored = _restore_compressed_metrics(run_dir) if progress["stage"] < trainer.num_stages else None
            if restored:
                log(restored)
            dropped, kept = _truncate_metrics(run_dir / runfiles.METRICS_FILE, progress["iteration"])
            if dropped:
                log(f"metrics.jsonl: dropped {dropped} row(s) after iteration {progress['iteration']} (redone now)")
            gap = _metrics_gap(run_dir / runfiles.METRICS_FILE, progress["iteration"], kept)
            if gap:
                log(gap)
            gone = _drop_outputs_after(run_dir, progress["stage"], trainer.num_stages)
            if gone:
                log(f"removed {', '.join(gone)}: not of the checkpoint this resume goes on from (redone now)")
            if progress["evals"] and not (run_dir / "results.json").is_file():
                write_results(run_dir, names, restore_evals(progress["evals"]), config)
    if state is None:
        state = trainer.init()
    # a finished run (resumed) trains nothing: it writes no new events file, and no metrics.jsonl (an
    # empty one beside a committed .xz would be what every reader then takes)
    writes_logs = main_process and progress["stage"] < trainer.num_stages
    tb = None
    if writes_logs:
        try:
            from tensorboardX import SummaryWriter

            # purge_step: TensorBoard drops the events of the redone iterations
            purge = progress["iteration"] * config.steps_per_iteration + 1 if resume else None
            tb = SummaryWriter(str(run_dir), purge_step=purge)
        except Exception as e:  # tensorboardX is optional at run time
            log(f"tensorboard disabled: {e}")

    evals = restore_evals(progress["evals"])
    S = len(config.seeds)
    iters, K = config.iterations_per_stage, config.iterations_per_call
    total_iters = iters * trainer.num_stages
    # evaluation keys per seed (Trainer.seed_keys): base + seed, tagged by the stage (+100 sampled, 999 diversity)
    eval_base = 10_000
    metrics_file = open(run_dir / runfiles.METRICS_FILE if writes_logs else os.devnull, "a")
    train_seconds, train_iters = 0.0, 0  # compiled calls only: the compile is left out of steps/s and ETA
    done_here = 0
    last_nsd = evals[-1]["nsd"].mean() * 100 if evals else None
    step_fn = None
    eval_compiled = False
    stop = _StopOnSigint(log)
    watchdog = StallWatchdog(0, str)  # watches nothing until the first compile, which may take minutes on a CPU

    def where() -> str:  # reads `progress` when called: the loop rebinds it at each stage end
        return stall_where(progress, trainer.num_stages, run_dir)

    def interrupted(at: str):
        ckpt.save(state, progress)
        return TrainingInterrupted(f"interrupted {at}: checkpoint saved; resume with: "
                                   f"python train.py --resume {run_dir}")

    try:
        with stop:
            while progress["stage"] < trainer.num_stages:
                stage, it = progress["stage"], progress["stage_iteration"]
                while it < iters:
                    active = min(K, iters - it)
                    data = trainer.stage_data(stage, it, active)
                    if step_fn is None:
                        # measured: 21 s (baseline, H100) to 118 s (de+sc, a cold H200); 58-89 s for
                        # de+sc on 2 CPU cores shared by two runs, up to 270 s by three
                        log(f"compiling the training step ({S} seed(s), {config.num_envs} envs; "
                            f"20 s to 2 min, longer while other runs share the machine)...")
                        t0 = time.time()
                        try:  # ahead of time, so that the compile is timed apart from the first call
                            step_fn = trainer.run_chunk.lower(state, data).compile()
                        except Exception:
                            step_fn = trainer.run_chunk
                        log(f"compiled in {time.time() - t0:.1f} s")
                        hint = cpu_stall_hint(jax.default_backend(), S, config.stall_timeout_s)
                        if hint:
                            log(hint)
                        watchdog = StallWatchdog(config.stall_timeout_s, where)
                    t0 = time.time()
                    try:
                        state, m = step_fn(state, data)
                    except TypeError as e:  # an input signature the ahead-of-time program does not take
                        log(f"recompiling the training step (new input signature: {first_line(e)})")
                        step_fn = trainer.run_chunk
                        state, m = step_fn(state, data)
                    m = _mask_episode_metrics(jax.device_get(m))
                    dt = time.time() - t0
                    watchdog.beat()
                    sps = active * config.steps_per_iteration * S / max(dt, 1e-9)
                    for j in range(active):
                        g = progress["iteration"] + j + 1
                        row = iteration_row(m, j, {"stage": stage + 1, "maze": names[stage], "iteration": g,
                                                   "env_steps": g * config.steps_per_iteration})
                        if j == active - 1:  # one timing per compiled call: its iterations share it
                            row[STEPS_PER_SECOND] = sps
                        metrics_file.write(json.dumps(row) + "\n")
                        if tb is not None:
                            for k, v in row.items():
                                # no value (no episode ended; a maze not in the stage yet): no event;
                                # any other NaN (a diverged loss) is logged as it is
                                if isinstance(v, float) and not (_gappy(k) and np.isnan(v)):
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
                        watchdog.beat()
                    if stopping:
                        return None
                # ---- stage end: evaluate every maze, checkpoint
                if not eval_compiled:
                    log(f"compiling the evaluation ({config.eval_episodes} episodes per maze) and evaluating...")
                    eval_compiled = True
                ev = jax.device_get(trainer.evaluate(state, trainer.seed_keys(eval_base, stage)))
                ev_d = {k: np.asarray(getattr(ev, k)) for k in STAGE_RESULT_KEYS}
                if config.eval_sampled:  # the authors evaluate with sampled actions: report both
                    evs = jax.device_get(trainer.evaluate(state, trainer.seed_keys(eval_base, 100 + stage), sampled=True))
                    ev_d.update({k: np.asarray(getattr(evs, k.removesuffix("_sampled"))) for k in SAMPLED_RESULT_KEYS})
                if main_process:
                    (run_dir / "eval").mkdir(exist_ok=True)
                    runfiles.save_npz_atomic(run_dir / "eval" / f"stage_{stage + 1}.npz",
                                             trajectories=np.asarray(ev.trajectories), final_xy=np.asarray(ev.final_xy),
                                             lengths=np.asarray(ev.lengths), mazes=np.array(names), **ev_d)
                evals.append(ev_d)
                last_nsd = ev_d["nsd"].mean() * 100
                watchdog.beat()
                log(f"stage {stage + 1} ({names[stage]}) done: NSD per maze "
                    + runfiles.named_percents(names, ev_d["nsd"].mean(0)) + f"; average {last_nsd:.1f}%"
                    + (f" (sampled actions {100 * ev_d['nsd_sampled'].mean():.1f}%)" if "nsd_sampled" in ev_d else "")
                    + f"; goal cell reached (mean action) in {100 * ev_d['success_rate'].mean():.1f}% of episodes")
                progress = {"stage": stage + 1, "stage_iteration": 0, "iteration": progress["iteration"],
                            "evals": [{k: v.tolist() for k, v in e.items()} for e in evals]}
                if main_process:
                    write_results(run_dir, names, evals, config)
                ckpt.save(state, progress)
                if stop.requested and progress["stage"] < trainer.num_stages:
                    raise TrainingInterrupted(f"interrupted after stage {stage + 1}: checkpoint saved; resume with: "
                                              f"python train.py --resume {run_dir}")
        if config.diversity_episodes > 0 and not (run_dir / "eval" / "diversity.npz").exists():
            # the paper's diversity plot: every context in one open room. Watched too (a resume that
            # starts here has compiled nothing yet); a stall ends the run, and `--resume` redoes this alone
            if watchdog.timeout_s <= 0:
                watchdog = StallWatchdog(config.stall_timeout_s, where)
            watchdog.beat()
            dv = jax.device_get(trainer.diversity(state, trainer.seed_keys(eval_base, 999), config.diversity_episodes))
            if main_process:
                # atomic: a resume skips this step when the file exists, so a torn one would stay
                runfiles.save_npz_atomic(run_dir / "eval" / "diversity.npz", trajectories=np.asarray(dv.trajectories),
                                         labels=np.array(names), room=np.array(names[trainer.open_room_index()]))
    finally:
        watchdog.close()
        metrics_file.close()
        if tb is not None:
            tb.close()
        ckpt.close()
    if not main_process:
        return None
    res = json.loads((run_dir / "results.json").read_text())
    log(f"finished: average NSD {res['average_nsd_percent']:.2f}% (paper baseline {BASELINE_NSD_PERCENT}%)")
    return res
