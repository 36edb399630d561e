"""The host side of a run: curriculum loop, logging, evaluation, checkpoints, resume, result files.

The run directory holds:
  config.json       the resolved TrainConfig
  metrics.jsonl     one line per training iteration (mean over seeds, plus per-seed returns)
  events.*          TensorBoard scalars (tensorboardX)
  eval/stage_<i>.npz   evaluation after stage i: per-seed per-maze SD/NSD/success/return and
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
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from cdan_jax.config import ConfigError, TrainConfig

PAPER_BASELINE_NSD = 57.87


def default_run_dir(config: TrainConfig) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{config.algo.replace('+', '')}-{config.preset or 'custom'}"


def prepare_run_dir(run_dir: Path, overwrite: bool, resume: bool) -> None:
    """Refuses an existing run directory unless --overwrite or --resume (before any compile)."""
    if run_dir.exists() and any(run_dir.iterdir()):
        if resume:
            if not (run_dir / "config.json").is_file():
                raise ConfigError(f"--resume {run_dir}: no config.json there (not a run directory)")
            return
        if not overwrite:
            raise ConfigError(f"run directory {run_dir} exists; pass --overwrite to replace it or --resume to continue it")
        shutil.rmtree(run_dir)
    elif resume:
        raise ConfigError(f"--resume {run_dir}: no such run directory")
    run_dir.mkdir(parents=True, exist_ok=True)


# ---------------------------------------------------------------------- checkpoints
class Checkpoints:
    """orbax CheckpointManager: the TrainState pytree plus a JSON of host progress.

    orbax writes each checkpoint into a temporary directory and renames it when
    complete, so a process killed mid-save leaves the previous checkpoint intact.
    """

    def __init__(self, directory: Path, max_to_keep: int = 2):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.manager = ocp.CheckpointManager(
            directory.resolve(),
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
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
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(self._flat(state)), progress=ocp.args.JsonSave(progress)), force=True)
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def restore(self, step: int, template):
        """Restores into the structure of `template` (e.g. a fresh `trainer.init()`)."""
        ocp = self._ocp
        leaves, treedef = jax.tree.flatten(template)
        abstract = {k: jax.ShapeDtypeStruct(x.shape, x.dtype) for k, x in self._flat(template).items()}
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), progress=ocp.args.JsonRestore()))
        saved = out["state"]
        leaves = [saved.get(f"leaf_{i:05d}", x) for i, x in enumerate(leaves)]
        return jax.tree.unflatten(treedef, leaves), out["progress"]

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
        "paper_baseline_nsd_percent": PAPER_BASELINE_NSD,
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
        for s, row in enumerate(nsd_mean):
            w.writerow([s] + [f"{v:.4f}" for v in row] + [f"{row.mean():.4f}"])
    hdr = "| model | " + " | ".join(maze_names) + " | % NSD | reward |"
    sep = "|---" * (len(maze_names) + 3) + "|"
    sd_row = f"| {config.algo} (SD, 2 m units) | " + " | ".join(
        f"{res['final'][n]['sd_units']:.2f}" for n in maze_names) + \
        f" | {res['average_nsd_percent']:.2f} ± {res['average_nsd_percent_std']:.2f} | {res['mean_return']:.2f} |"
    lines = [f"# Results: {config.algo}, seeds {list(config.seeds)}", "", "Final shortened distance per maze (Table 1 layout):", "",
             hdr, sep, sd_row, "", "NSD[stage, maze] (%, mean over seeds; row = after training stage):", "",
             "| after stage | " + " | ".join(maze_names) + " | avg |", "|---" * (len(maze_names) + 2) + "|"]
    for s, row in enumerate(nsd_mean):
        lines.append(f"| {s} ({maze_names[s] if s < len(maze_names) else ''}) | " +
                     " | ".join(f"{100 * v:.1f}" for v in row) + f" | {100 * row.mean():.1f} |")
    ci = res["average_nsd_percent_ci95"]
    lines += ["", f"Average NSD {res['average_nsd_percent']:.2f}%" + (f" ± {ci:.2f} (95% interval over {len(config.seeds)} seeds)" if ci is not None else " (one seed: no interval)")
              + (f"; with sampled actions {res['average_nsd_sampled_percent']:.2f}%" if "average_nsd_sampled_percent" in res else "") + "."]
    lines += ["", "Forgetting (best NSD before the end minus final, %): " + ", ".join(
        f"{n} {100 * v:.1f}" for n, v in zip(maze_names, cm["forgetting"]) if not np.isnan(v)),
              "Zero-shot transfer (NSD on maze i just before stage i, %): " + ", ".join(
        f"{n} {100 * v:.1f}" for n, v in zip(maze_names, cm["zero_shot"]) if not np.isnan(v)), ""]
    (run_dir / "results.md").write_text("\n".join(lines))
    return res


# ---------------------------------------------------------------------- the loop
def run_training(config: TrainConfig, run_dir: Path, *, resume: bool = False, overwrite: bool = False,
                 log: Callable[[str], None] = print, stop_after_iterations: int | None = None) -> dict | None:
    """Trains the curriculum; returns the results dict (None if stopped early on purpose).

    ``stop_after_iterations`` ends the process-level loop after that many iterations
    in this call (tests use it to simulate a killed run; a checkpoint is written first).
    """
    from cdan_jax.trainer import Trainer

    run_dir = Path(run_dir)
    if resume:
        saved = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
        config = dataclasses.replace(saved, run_dir=str(run_dir))
    # several hosts (train.py --distributed): every process computes, process 0 writes files
    main_process = jax.process_index() == 0
    if main_process:
        prepare_run_dir(run_dir, overwrite=overwrite, resume=resume)
        (run_dir / "config.json").write_text(config.to_json() + "\n")
    trainer = Trainer(config)
    names = [m.name for m in trainer.maze_list]
    ckpt = Checkpoints(run_dir / "checkpoints")
    tb = None
    if main_process:
        try:
            from tensorboardX import SummaryWriter
            tb = SummaryWriter(str(run_dir))
        except Exception as e:  # tensorboardX is optional at run time
            log(f"tensorboard disabled: {e}")
    else:
        log = lambda s: None  # noqa: E731

    state = trainer.init()
    progress = {"stage": 0, "stage_iteration": 0, "iteration": 0, "evals": []}
    if resume and ckpt.latest() is not None:
        state, progress = ckpt.restore(ckpt.latest(), state)
        if trainer.num_devices > 1:
            state = jax.device_put(state, trainer.state_shardings(state))
        log(f"resumed {run_dir} at stage {progress['stage']} iteration {progress['stage_iteration']}")
    evals = [{k: np.asarray(v) for k, v in e.items()} for e in progress["evals"]]
    S = len(config.seeds)
    iters, K = config.iterations_per_stage, config.iterations_per_call
    total_iters = iters * trainer.num_stages
    eval_key = jax.random.PRNGKey(10_000 + config.seeds[0])
    metrics_file = open(run_dir / "metrics.jsonl" if main_process else os.devnull, "a")
    t_start, steps_at_start = time.time(), progress["iteration"]
    done_here = 0
    last_nsd = evals[-1]["nsd"].mean() * 100 if evals else float("nan")
    try:
        while progress["stage"] < trainer.num_stages:
            stage, it = progress["stage"], progress["stage_iteration"]
            while it < iters:
                active = min(K, iters - it)
                t0 = time.time()
                state, m = trainer.run_chunk(state, trainer.stage_data(stage, it, active))
                m = jax.device_get(m)
                dt = time.time() - t0
                for j in range(active):
                    g = progress["iteration"] + j + 1
                    row = {"stage": stage, "maze": names[stage], "iteration": g,
                           "env_steps": g * config.steps_per_iteration}
                    for k, v in m.items():
                        row[k] = float(np.mean(v[:, j]))
                    row["episode/return_per_seed"] = [float(x) for x in m["episode/return"][:, j]]
                    metrics_file.write(json.dumps(row) + "\n")
                    if tb is not None:
                        for k, v in row.items():
                            if isinstance(v, float):
                                tb.add_scalar(k, v, row["env_steps"])
                it += active
                progress["iteration"] += active
                progress["stage_iteration"] = it
                done_here += active
                sps = active * config.steps_per_iteration * S / max(dt, 1e-9)
                if tb is not None:
                    tb.add_scalar("train/steps_per_second", sps, progress["iteration"] * config.steps_per_iteration)
                elapsed = time.time() - t_start
                rate = (progress["iteration"] - steps_at_start) / max(elapsed, 1e-9)
                eta = (total_iters - progress["iteration"]) / max(rate, 1e-9)
                log(f"stage {stage + 1}/{trainer.num_stages} ({names[stage]}) it {it}/{iters} "
                    f"steps {progress['iteration'] * config.steps_per_iteration:,} "
                    f"{sps:,.0f} steps/s return {np.nanmean(m['episode/return'][:, active - 1]):.2f} "
                    f"last NSD {last_nsd:.1f}% ETA {eta / 60:.1f} min")
                metrics_file.flush()
                periodic = it < iters and progress["iteration"] % config.checkpoint_every < active
                stopping = stop_after_iterations is not None and done_here >= stop_after_iterations
                if periodic or stopping:
                    ckpt.save(state, progress)
                if stopping:
                    return None
            # ---- stage end: evaluate every maze, checkpoint
            ev = jax.device_get(trainer.evaluate(state, jax.random.fold_in(eval_key, stage)))
            ev_d = {k: np.asarray(getattr(ev, k)) for k in
                    ("sd_m", "sd_units", "nsd", "success_rate", "mean_return", "mean_length")}
            if config.eval_sampled:  # the authors evaluate with sampled actions: report both
                evs = jax.device_get(trainer.evaluate(state, jax.random.fold_in(eval_key, 100 + stage), sampled=True))
                ev_d.update(nsd_sampled=np.asarray(evs.nsd), success_rate_sampled=np.asarray(evs.success_rate))
            if main_process:
                (run_dir / "eval").mkdir(exist_ok=True)
                np.savez_compressed(run_dir / "eval" / f"stage_{stage}.npz",
                                    trajectories=np.asarray(ev.trajectories), final_xy=np.asarray(ev.final_xy),
                                    lengths=np.asarray(ev.lengths), mazes=np.array(names), **ev_d)
            evals.append(ev_d)
            last_nsd = ev_d["nsd"].mean() * 100
            log(f"stage {stage + 1} ({names[stage]}) done: NSD per maze " + ", ".join(
                f"{n} {100 * v:.1f}" for n, v in zip(names, ev_d["nsd"].mean(0))) + f"; average {last_nsd:.1f}%"
                + (f" (sampled actions {100 * ev_d['nsd_sampled'].mean():.1f}%)" if "nsd_sampled" in ev_d else ""))
            progress = {"stage": stage + 1, "stage_iteration": 0, "iteration": progress["iteration"],
                        "evals": [{k: v.tolist() for k, v in e.items()} for e in evals]}
            if main_process:
                write_results(run_dir, names, evals, config)
            ckpt.save(state, progress)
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
    log(f"finished: average NSD {res['average_nsd_percent']:.2f}% (paper baseline {PAPER_BASELINE_NSD}%)")
    return res
