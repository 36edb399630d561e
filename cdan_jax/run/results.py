"""A run's result files from its per-stage evaluations: results.json / results.csv / results.md.

NSD[stage, maze], the final per-maze numbers, average NSD (with a 95% interval over seeds),
the goal-cell success rate, forgetting and zero-shot transfer, in Table 1's layout.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from cdan_jax import runfiles
from cdan_jax.config import TrainConfig
from cdan_jax.paper import BASELINE_NSD_PERCENT


# what a zero-shot number means when the context went through the running statistics
ZERO_SHOT_NOTE = ("The context was normalised with the observation (--normalize-context true): a maze not "
                  "trained yet shows the policy its one-hot entry at 1e6, which saturates the policy, so its "
                  "zero-shot NSD is that of one fixed action (README, 'The context and the observation statistics').")


# why results.md and table1.md show the goal-cell rate beside NSD
SUCCESS_NOTE = ("NSD scores where an episode ends, so it does not tell a policy that stops near the goal cell "
                "from one that enters it; the success rate does (README, \"% success beside NSD\").")


# a stage's evaluation as the trainer keeps it (progress, eval/stage_<i>.npz) and write_results reads it:
# per-seed per-maze arrays [S, n_mazes]; the sampled-action pair only with --eval-sampled
STAGE_RESULT_KEYS = ("sd_m", "sd_units", "nsd", "success_rate", "mean_return", "mean_length")
SAMPLED_RESULT_KEYS = ("nsd_sampled", "success_rate_sampled")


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


def forgetting_percent_per_seed(nsd_per_seed) -> np.ndarray | None:
    """Average forgetting (%) of each seed's own NSD[stage, maze] matrix: [S] from [S, stages,
    mazes] (fractions); None while no maze has a stage after its own.

    This is the forgetting to put an interval on. ``average_forgetting_percent`` in results.json
    is the forgetting of the seed-mean matrix instead, and is smaller wherever seeds peak at
    different stages (the best stage of the mean is not each seed's best)."""
    per_maze = forgetting_per_maze_per_seed(nsd_per_seed)
    if np.all(np.isnan(per_maze)):
        return None
    return 100 * np.nanmean(per_maze, axis=1)


def forgetting_per_maze_per_seed(nsd_per_seed) -> np.ndarray:
    """Each seed's forgetting per maze (fractions): [S, mazes] from [S, stages, mazes]; NaN for a
    maze with no stage after its own (the last maze, or a run cut short)."""
    m = np.asarray(nsd_per_seed, np.float64)
    if m.ndim != 3:
        raise ValueError(f"nsd_per_seed: expected [seeds, stages, mazes], got shape {m.shape}")
    return np.stack([continual_metrics(a)["forgetting"] for a in m])


def forgetting_fields(nsd_per_seed, maze_names) -> dict:
    """results.json's per-seed forgetting keys (``forgetting_percent_*``, ``forgetting_per_maze_*``)
    from NSD [S, stages, mazes] (fractions); empty while no maze has a stage after its own. A
    maze's entries are left out where no seed has a forgetting for it (the last maze)."""
    fps = forgetting_percent_per_seed(nsd_per_seed)
    if fps is None:
        return {}
    fpm = 100 * forgetting_per_maze_per_seed(nsd_per_seed)  # [S, mazes]
    cols = {n: fpm[:, i] for i, n in enumerate(maze_names) if not np.all(np.isnan(fpm[:, i]))}
    return {"forgetting_percent_per_seed": fps.tolist(), "forgetting_percent_seed_mean": float(fps.mean()),
            "forgetting_percent_ci95": ci95_or_none(fps),
            "forgetting_per_maze_per_seed": {n: c.tolist() for n, c in cols.items()},
            "forgetting_per_maze_seed_mean": {n: float(c.mean()) for n, c in cols.items()},
            "forgetting_per_maze_ci95": {n: ci95_or_none(c) for n, c in cols.items()}}


def seed_average_fields(name: str, per_stage) -> dict:
    """results.json's keys for one evaluation quantity from its values per stage [stages, S, mazes]
    (fractions): ``<name>_matrix`` (the seed mean per stage and maze), ``<name>_matrix_per_seed``
    ([S, stages, mazes], as ``nsd_matrix_per_seed``) and the final stage's average over the mazes
    per seed, ``average_<name>_percent`` with ``_per_seed`` and ``_ci95``. For
    ``nsd_sampled`` (the sampled-action NSD) and ``success`` (the share of episodes that entered the
    goal cell: `SUCCESS_NOTE` says why it stands beside NSD)."""
    per_stage = np.asarray(per_stage)
    if per_stage.ndim != 3:
        raise ValueError(f"{name}: expected [stages, seeds, mazes], got shape {per_stage.shape}")
    seed_avg = per_stage[-1].mean(axis=-1)  # [S]
    return {f"average_{name}_percent": float(100 * seed_avg.mean()),
            f"average_{name}_percent_per_seed": (100 * seed_avg).tolist(),
            f"average_{name}_percent_ci95": ci95_or_none(100 * seed_avg),
            f"{name}_matrix": per_stage.mean(axis=1).tolist(),
            f"{name}_matrix_per_seed": per_stage.transpose(1, 0, 2).tolist()}


def _f(x):
    return None if x is None or (isinstance(x, float) and np.isnan(x)) else float(x)


def ci95_half_width(values) -> float:
    """Half-width of the 95% Student-t interval of the mean over seeds (NaN for one seed)."""
    v = np.asarray(values, np.float64)
    if v.size < 2:
        return float("nan")
    from scipy import stats

    return float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size))


def ci95_or_none(values) -> float | None:
    """``ci95_half_width`` as JSON and the tables want it: None where there is no interval (one seed)."""
    return _f(ci95_half_width(values))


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
        "average_nsd_percent_ci95": ci95_or_none(100 * per_seed_avg),
        # forgetting of the seed-mean matrix (kept for the committed results); the per-seed figures
        # below are the ones with an interval, and the ones Table 1 shows
        "average_forgetting_percent": _f(100 * np.nanmean(cm["forgetting"])) if np.any(~np.isnan(cm["forgetting"])) else None,
        "mean_return": float(last["mean_return"].mean()),
        "forgetting": {n: _f(v) for n, v in zip(maze_names, cm["forgetting"])},
        "zero_shot_transfer": {n: _f(v) for n, v in zip(maze_names, cm["zero_shot"])},
        "paper_baseline_nsd_percent": BASELINE_NSD_PERCENT,
    }
    res.update(forgetting_fields(nsd.transpose(1, 0, 2), maze_names))
    res.update(seed_average_fields("success", np.stack([e["success_rate"] for e in evals])))
    if "nsd_sampled" in last:  # the authors' evaluation: sampled actions
        res.update(seed_average_fields("nsd_sampled", np.stack([e["nsd_sampled"] for e in evals])))
    # each file replaced whole (runfiles.write_text_atomic): a kill mid-write keeps the last stage's
    runfiles.write_text_atomic(run_dir / "results.json", json.dumps(res, indent=2) + "\n")
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["after_stage"] + list(maze_names) + ["average"])
    for s, row in enumerate(nsd_mean, start=1):  # stages count from 1, as the console does
        w.writerow([s] + [f"{v:.4f}" for v in row] + [f"{row.mean():.4f}"])
    runfiles.write_text_atomic(run_dir / "results.csv", fh.getvalue())
    runfiles.write_text_atomic(run_dir / "results.md", results_markdown(res, config))
    return res


def _with_derived_fields(res: dict) -> dict:
    """A results.json dict with the fields results.json gained later (the NSD interval; the
    per-seed forgetting and its intervals, a0a215d) filled in from its
    ``nsd_matrix_per_seed``, as `write_results` computes them; a dict that has them is unchanged."""
    res = dict(res)
    res.setdefault("average_nsd_percent_ci95", ci95_or_none(res["average_nsd_percent_per_seed"]))
    for key, value in forgetting_fields(res["nsd_matrix_per_seed"], res["mazes"]).items():
        res.setdefault(key, value)  # per key: some files have the per-seed keys but not the per-maze ones
    return res


def success_summary(res: dict) -> tuple[float | None, float | None, list | None]:
    """A results.json dict's final goal-cell rate for Table 1: (average % over the mazes, its 95%
    interval, per seed). A file written before the success keys (10e7967) gives the average from
    its per-maze ``final`` rates (seed means, so exact) with no interval and no per-seed values;
    one without those gives Nones. (results.md shows the rate only where results.json has the
    keys, so that the committed results.md files stay what `rebuild_results_md` writes.)"""
    if "average_success_percent" in res:
        return (res["average_success_percent"], res.get("average_success_percent_ci95"),
                res.get("average_success_percent_per_seed"))
    rates = [res.get("final", {}).get(n, {}).get("success_rate") for n in res.get("mazes", ())]
    if not rates or None in rates:
        return None, None, None
    return 100 * float(np.mean(rates)), None, None


def results_markdown(res: dict, config: TrainConfig) -> str:
    """results.md from a results.json dict alone (what `write_results` writes, and what
    `rebuild_results_md` rewrites for a run whose results.md an older formatter wrote).

    ``config``: the run's; where it normalised the context, `ZERO_SHOT_NOTE` follows."""
    res = _with_derived_fields(res)
    maze_names, seeds = res["mazes"], res["seeds"]
    nsd_mean = np.asarray(res["nsd_matrix"], np.float64)
    ci = res["average_nsd_percent_ci95"]
    sd_row = runfiles.sd_row_markdown(
        f"{res['algo']} (SD, 2 m units)", [res["final"][n]["sd_units"] for n in maze_names],
        # ± the 95% interval, as table1.md shows it (the _std keys are population stds, ddof 0: no ±)
        f"{res['average_nsd_percent']:.2f}" + (f" ± {ci:.2f}" if ci is not None else " (1 seed)"),
        f"{res['mean_return']:.2f}")
    lines = [f"# Results: {res['algo']}, seeds {list(seeds)}", "", "Final shortened distance per maze (Table 1 layout):", "",
             *runfiles.md_header(["model", *maze_names, "% NSD", "reward"]), sd_row, "",
             "NSD[stage, maze] (%, mean over seeds; row = after training stage):", "",
             *runfiles.nsd_matrix_markdown(nsd_mean, maze_names)]
    lines += ["", f"Average NSD {res['average_nsd_percent']:.2f}%" + (f" ± {ci:.2f} (95% interval over {len(seeds)} seeds)" if ci is not None else " (one seed: no interval)")
              + (f"; with sampled actions {res['average_nsd_sampled_percent']:.2f}%" if "average_nsd_sampled_percent" in res else "") + "."]
    forgetting = [res["forgetting"][n] for n in maze_names]  # of the seed-mean matrix; None = undefined
    lines += ["", "Forgetting (a maze's best NSD from its own stage to the one before the last, minus its final "
              "NSD, %, of the seed-mean matrix): "
              + runfiles.named_percents(maze_names, forgetting, skip_undefined=True)]
    if "forgetting_percent_per_seed" in res:
        fps, fci = np.asarray(res["forgetting_percent_per_seed"]), res["forgetting_percent_ci95"]
        lines += [f"Average forgetting per seed (each seed's own matrix, %): {', '.join(f'{x:.2f}' for x in fps)}; "
                  f"mean {fps.mean():.2f}" + (f" ± {fci:.2f} (95% interval)" if fci is not None else "") + "."]
        lines += ["Forgetting per maze, mean of each seed's own" + (" ± 95% interval" if fci is not None else "") + " (%): "
                  + ", ".join(f"{n} {res['forgetting_per_maze_seed_mean'][n]:.1f}"
                              + ("" if res["forgetting_per_maze_ci95"][n] is None else f" ± {res['forgetting_per_maze_ci95'][n]:.1f}")
                              for n in res["forgetting_per_maze_seed_mean"]) + "."]
    if "average_success_percent" in res:
        lines += ["Goal cell reached at the final evaluation (mean action, % of episodes, mean over seeds): "
                  + runfiles.named_percents(maze_names, [res["final"][n].get("success_rate") for n in maze_names])
                  + "; average " + runfiles.fmt_interval(res["average_success_percent"], res.get("average_success_percent_ci95"), 1)
                  + f". {SUCCESS_NOTE}"]
    lines += ["Zero-shot transfer (NSD on maze i just before stage i, %): "
              + runfiles.named_percents(maze_names, [res["zero_shot_transfer"][n] for n in maze_names],
                                        skip_undefined=True), ""]
    if config.normalize_observations and config.normalize_context:
        lines += [ZERO_SHOT_NOTE, ""]
    return "\n".join(lines)


def rebuild_results_md(run_dir: Path) -> str:
    """Rewrite ``run_dir/results.md`` from its results.json and config.json with today's formatter
    (results.json is left as it is) -> the new text. Before 285e9d6 results.md showed the
    population std over seeds after the ±, where table1.md shows the 95% interval."""
    run_dir = Path(run_dir)
    res = json.loads((run_dir / "results.json").read_text())
    config = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    text = results_markdown(res, config)
    runfiles.write_text_atomic(run_dir / "results.md", text)
    return text


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(allow_abbrev=False, prog="python -m cdan_jax.run.results",
                                 description="Rewrite RUN_DIR/results.md from its results.json and config.json.")
    ap.add_argument("run_dirs", nargs="+", type=Path, help="run directories (results.json and config.json)")
    args = ap.parse_args(argv)
    missing = [str(d) for d in args.run_dirs if not ((d / "results.json").is_file() and (d / "config.json").is_file())]
    if missing:
        ap.error(f"no results.json and config.json in: {', '.join(missing)}")
    for d in args.run_dirs:
        before = (d / "results.md").read_text() if (d / "results.md").exists() else None
        after = rebuild_results_md(d)
        print(f"{d}: {'unchanged' if before == after else 'rewritten'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
