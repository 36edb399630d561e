"""Read out a curriculum probe (e.g. `shaft.curriculum`): per-seed NSD, zero-shot transfer and each new
maze's training progress at the start of its own stage, per row, with paired differences by seed.

    python benchmarks/probes/shaft_readout.py raw=RUN_DIR[,RUN_DIR...] ref=RUN_DIR[,...] \
        [--start-iterations 5] [--stages N] [--seeds 0,1,2] [--all-pairs] [--out readout.json]

A row may span several run directories (seeds run in separate calls); their seeds are concatenated
and must not repeat. Differences are `row - first row`, paired by seed, over the seeds both rows have,
with the 95% Student-t half-width (`cdan_jax.run.results.ci95_half_width`) and the two-sided p of the
paired t-test (`paired_p`; one of many read-outs, so a small p here is a lead, not a finding).

Read-outs, all in % NSD except the progress ones:
- `nsd_per_seed[seed][stage][maze]`: the evaluation after each stage (results.json).
- `zero_shot[maze]`: maze j's NSD after stage j-1, before it was ever trained (from stage 2 on).
- `own_stage[maze]`: maze j's NSD after its own stage j (the diagonal).
- `final_average`: the average over mazes after the last stage.
- `final_success_average`: the share of evaluation episodes (mean action) that entered the goal cell
  after the last stage, averaged over the mazes, in %: from results.json's `success_matrix_per_seed`
  (runs from 44c74d3 on); read over all its stages, from `average_success_percent_per_seed` (from
  10e7967 on) or, for a one-seed directory, its per-maze `final` rates (`success_summary`). None
  for a row where a directory has none of these; it is then not compared.
- `final_forgetting`: each seed's forgetting, averaged over the mazes trained before the last stage
  (Table 1's forgetting column per seed, `forgetting_percent_per_seed`): a maze's best NSD from its
  own stage to the one before the last, minus its final NSD. None with fewer than two stages.
- `summary[row][key]`, for the final average, the goal-cell rate and the forgetting: the row's mean
  over its seeds, the 95% t half-width, the SD (n - 1) and, for every row after the first, the
  one-sided F test that the first row's variance is the larger (`variance_ratio`: ratio first / row
  on n_first - 1 and n_row - 1 degrees of freedom, unpaired), with the Brown-Forsythe p beside it;
  `summary[row]["stage_spread"]`: the SD over seeds after each stage and whether the seeds behind
  catch up in the last stage (`stage_spread`). Descriptive, like the rest.
- `stage_start_progress[maze]`: the new maze's `maze/<name>/progress_per_step` (training, all seeds of
  the run directory pooled) over the first `--start-iterations` iterations of its stage: how much of
  what the policy learnt elsewhere it brings to the new maze. `stage_end_progress` is the same over the
  last iterations of the stage.

Rows compared must have evaluated the same number of stages, or "final" would pair one row's stage 2
with another's stage 3. `--stages N` reads every row over its first N stages (a row cut short in
stage 3 against rows that finished, at N = 2), and not the training progress of a later stage; a
row with fewer than N is refused. `--seeds 0,1,2` reads every row over those seeds only (a final
table on seeds 0-2 from runs that vmapped more): a run directory without any of them is dropped,
and the training progress of one with some stays its mean over all its seeds.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.probes.summarize_run import read_metrics
from cdan_jax.run.results import ci95_half_width, continual_metrics, forgetting_percent_per_seed, success_summary


def stage_progress(rows: list[dict], mazes: list[str], k: int) -> tuple[dict, dict]:
    """({maze: mean over the first k iterations of its own stage}, {maze: same over the last k}).

    Stage i (1-based) introduces mazes[i-1]; NaN entries (no env of that maze reset yet) are skipped.
    """
    start, end = {}, {}
    for i, maze in enumerate(mazes, start=1):
        key = f"maze/{maze}/progress_per_step"
        vals = [r[key] for r in rows if r.get("stage") == i and isinstance(r.get(key), (int, float))]
        vals = [v for v in vals if np.isfinite(v)]
        start[maze] = float(np.mean(vals[:k])) if vals else float("nan")
        end[maze] = float(np.mean(vals[-k:])) if vals else float("nan")
    return start, end


def final_success_per_seed(res: dict, stages: int | None) -> np.ndarray | None:
    """[S] % of evaluation episodes that entered the goal cell after the last stage read (the
    first `stages`, or all), averaged over the mazes; None where results.json cannot give it per
    seed (a several-seed run written before the success keys, or a run without
    `success_matrix_per_seed` read over fewer stages than it evaluated: its other keys are the last
    stage's)."""
    if "success_matrix_per_seed" in res:
        m = np.asarray(res["success_matrix_per_seed"], np.float64)  # [S, stages, mazes]
        return 100 * m[:, (stages or m.shape[1]) - 1].mean(axis=-1)
    if stages not in (None, len(res["nsd_matrix_per_seed"][0])):
        return None  # the other keys are the last stage's
    mean, _, per_seed = success_summary(res)
    if per_seed is not None:
        return np.asarray(per_seed, np.float64)
    return np.array([mean]) if mean is not None and len(res["seeds"]) == 1 else None


def read_row(run_dirs: list[Path], k: int, stages: int | None = None) -> dict:
    """One row's read-outs over its run directories (seeds concatenated), over the first `stages`
    stages (None: all that every directory evaluated)."""
    if stages is not None and stages < 1:
        raise ValueError(f"--stages must be at least 1, got {stages}")
    seeds, nsd, mazes, success, dir_seeds = [], [], None, [], []
    start, end = [], []
    for rd in run_dirs:
        if not (rd / "results.json").is_file():
            raise FileNotFoundError(f"{rd}: no results.json (the run ended before its first evaluation?)")
        res = json.loads((rd / "results.json").read_text())
        if mazes is not None and res["mazes"] != mazes:
            raise ValueError(f"{rd}: mazes {res['mazes']} differ from {mazes}")
        mazes = res["mazes"]
        seeds += list(res["seeds"])
        dir_seeds.append(list(res["seeds"]))
        m = 100 * np.asarray(res["nsd_matrix_per_seed"], np.float64)  # [S, stages, mazes]
        if stages is not None:
            if m.shape[1] < stages:
                raise ValueError(f"{rd}: {m.shape[1]} stage(s) evaluated, fewer than --stages {stages}")
            m = m[:, :stages]
        nsd.append(m)
        success.append(final_success_per_seed(res, stages))
        s, e = stage_progress(read_metrics(rd), mazes, k)
        for maze in mazes[stages or len(mazes):]:  # a stage past --stages may be cut short: not read
            s[maze] = e[maze] = float("nan")
        start.append(s)
        end.append(e)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds repeat across {run_dirs}: {seeds}")
    if len({x.shape[1] for x in nsd}) > 1:
        raise ValueError(f"{run_dirs}: the directories evaluated {[x.shape[1] for x in nsd]} stages; "
                         "pass --stages to read them over the same ones")
    m = np.concatenate(nsd)  # [S, stages, mazes]
    per_seed = [continual_metrics(ms) for ms in m]  # Table 1's own final average and zero-shot row
    zero_shot = np.stack([c["zero_shot"] for c in per_seed])  # [S, mazes], NaN where undefined
    forgetting = forgetting_percent_per_seed(m / 100)  # [S], Table 1's forgetting column per seed
    # full precision here: the paired statistics are computed from these; only the output is rounded
    return {
        "run_dirs": [str(p) for p in run_dirs], "dir_seeds": dir_seeds, "seeds": seeds, "mazes": mazes,
        "nsd_per_seed": m.tolist(),
        "final_average": [float(c["average_nsd"]) for c in per_seed],
        "final_success_average": (None if any(x is None for x in success)
                                  else np.concatenate(success).astype(float).tolist()),
        "final_forgetting": None if forgetting is None else forgetting.astype(float).tolist(),
        "zero_shot": {mz: zero_shot[:, j].tolist() for j, mz in enumerate(mazes)
                      if np.isfinite(zero_shot[:, j]).any()},
        "own_stage": {mazes[j]: m[:, j, j].tolist() for j in range(min(m.shape[1], len(mazes)))},
        "stage_start_progress": start, "stage_end_progress": end,
    }


def select_seeds(row: dict, seeds: list[int]) -> dict:
    """``row`` (a `read_row` result) over ``seeds`` only, in that order: every per-seed read-out is
    cut to them (`nsd_per_seed` [S', stages, mazes]; `final_average`, `final_success_average`,
    `final_forgetting` and each maze's `zero_shot` and `own_stage` [S']), so the means and the
    paired statistics are over these seeds. The training progress is a mean over all the seeds of
    a run directory (the metrics log holds no per-seed value): the directories that hold none of
    ``seeds`` are dropped, with their progress, and the others keep theirs as it is. An empty or
    repeated list, or a seed the row lacks, is refused."""
    if not seeds:
        raise ValueError("--seeds: no seed given")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds repeat: {seeds} (a seed twice would count its pair twice)")
    missing = [s for s in seeds if s not in row["seeds"]]
    if missing:
        raise ValueError(f"{row['run_dirs']}: no seed(s) {missing} (the row has {row['seeds']})")
    idx = [row["seeds"].index(s) for s in seeds]
    keep = [j for j, ds in enumerate(row["dir_seeds"]) if any(s in ds for s in seeds)]

    def cut(v):
        return None if v is None else [v[i] for i in idx]

    return dict(row, seeds=list(seeds), nsd_per_seed=cut(row["nsd_per_seed"]), final_average=cut(row["final_average"]),
                final_success_average=cut(row["final_success_average"]),
                final_forgetting=cut(row["final_forgetting"]),
                zero_shot={m: cut(v) for m, v in row["zero_shot"].items()},
                own_stage={m: cut(v) for m, v in row["own_stage"].items()},
                run_dirs=[row["run_dirs"][j] for j in keep],
                dir_seeds=[[s for s in row["dir_seeds"][j] if s in seeds] for j in keep],
                stage_start_progress=[row["stage_start_progress"][j] for j in keep],
                stage_end_progress=[row["stage_end_progress"][j] for j in keep])


def _paired(a: dict, b: dict, pick) -> dict:
    """`pick(row)` gives one value per seed; the difference a - b over the seeds both rows have."""
    common = [s for s in a["seeds"] if s in b["seeds"]]
    va = dict(zip(a["seeds"], pick(a), strict=True))  # strict: a read-out not cut with its seeds fails here
    vb = dict(zip(b["seeds"], pick(b), strict=True))
    d = np.array([va[s] - vb[s] for s in common])
    return {"seeds": common, "per_seed": np.round(d, 3).tolist(),  # rounded for the output; the statistics use d
            "mean": float(d.mean()) if d.size else float("nan"), "ci95": ci95_half_width(d), "p": paired_p(d)}


def paired_p(d) -> float:
    """Two-sided p of the paired t-test that the per-seed differences `d` have mean 0 (NaN under two
    seeds or with no spread)."""
    d = np.asarray(d, np.float64)
    if d.size < 2 or not d.std(ddof=1) > 0:
        return float("nan")
    from scipy import stats

    return float(stats.ttest_1samp(d, 0.0).pvalue)


SUMMARY_KEYS = ("final_average", "final_success_average", "final_forgetting")


def variance_ratio(ref, row) -> dict:
    """One-sided F test that ``ref``'s per-seed values vary more than ``row``'s: the ratio
    var(ref) / var(row) (SDs with n - 1) and p = P(F >= ratio) on (len(ref) - 1, len(row) - 1)
    degrees of freedom; beside it the two-sided Brown-Forsythe p (Levene's test about the medians).
    The F test assumes normal values and leans on each one, so with few seeds the Brown-Forsythe
    p is the check on it. The one-sided p is for a direction chosen before the data was seen.
    Unpaired: where the rows share seeds and their values correlate, the F test is conservative.
    NaN under two values on either side or with no spread in ``row``."""
    a, b = np.asarray(ref, np.float64), np.asarray(row, np.float64)
    df = [int(a.size) - 1, int(b.size) - 1]
    if a.size < 2 or b.size < 2 or not b.std(ddof=1) > 0:
        return {"ratio": float("nan"), "df": df, "p_one_sided": float("nan"),
                "brown_forsythe_p": float("nan")}
    from scipy import stats

    ratio = float(a.var(ddof=1) / b.var(ddof=1))
    return {"ratio": ratio, "df": df, "p_one_sided": float(stats.f.sf(ratio, a.size - 1, b.size - 1)),
            "brown_forsythe_p": float(stats.levene(a, b, center="median").pvalue)}


def stage_spread(nsd_per_seed) -> dict:
    """Where a row's seed-to-seed spread arises. nsd_per_seed: [S, stages, mazes] in %.
    ``sd_after_stage`` [stages]: the SD over seeds (n - 1) of the maze average after each stage;
    ``last_gain_corr``: the correlation over seeds between the average after the next-to-last stage
    and its gain in the last (negative: the seeds behind catch up; the evaluation noise of the
    next-to-last stage pushes it negative in every row alike). NaN under three seeds, one stage or
    no spread."""
    a = np.asarray(nsd_per_seed, np.float64).mean(axis=-1)  # [S, stages]
    sd = a.std(axis=0, ddof=1) if a.shape[0] > 1 else np.full(a.shape[1], np.nan)
    corr = pearson(a[:, -2], a[:, -1] - a[:, -2]) if a.shape[1] >= 2 else float("nan")
    return {"sd_after_stage": sd.tolist(), "last_gain_corr": corr}


def pearson(x, y) -> float:
    """The Pearson correlation of two [n] arrays; NaN under three entries or where either has no
    spread (a NaN entry gives NaN)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.size < 3 or not (x.std() > 0 and y.std() > 0):
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def summarize(rows: dict) -> dict:
    """{row: {key: mean, 95% t half-width, SD (n - 1), n, and against the first row its
    `variance_ratio`}} for each of `SUMMARY_KEYS` the row has, and ``stage_spread``: the row's
    `stage_spread`. Unpaired: over each row's own seeds."""
    names = list(rows)
    ref = rows[names[0]]
    out = {}
    for name, r in rows.items():
        out[name] = {}
        for key in SUMMARY_KEYS:
            if r.get(key) is None:
                continue
            v = np.asarray(r[key], np.float64)
            s = {"n": int(v.size), "mean": float(v.mean()), "ci95": ci95_half_width(v),
                 "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan")}
            if name != names[0] and ref.get(key) is not None:
                s["variance_ratio_vs_first"] = variance_ratio(ref[key], v)
            out[name][key] = s
        if "nsd_per_seed" in r:
            out[name]["stage_spread"] = stage_spread(r["nsd_per_seed"])
    return out


def compare(rows: dict, all_pairs: bool = False) -> dict:
    """Each later row against the first (``all_pairs``: against every earlier row), paired by seed:
    the final average, each maze's final NSD, each maze's zero-shot NSD and its NSD after its own
    stage. Keys are ``"later - earlier"``."""
    names = list(rows)
    n_stages = {n: len(r["nsd_per_seed"][0]) for n, r in rows.items()}
    if len(set(n_stages.values())) > 1:
        raise ValueError(f"rows evaluated different numbers of stages {n_stages}; pass --stages N "
                         "to compare them over the first N")
    pairs = [(n, m) for j, n in enumerate(names) for m in (names[:j] if all_pairs else names[:1]) if n != m]
    out = {}
    for name, ref_name in pairs:
        r, ref = rows[name], rows[ref_name]
        d = {"final_average": _paired(r, ref, lambda x: x["final_average"])}
        for key in ("final_success_average", "final_forgetting"):
            if r.get(key) is not None and ref.get(key) is not None:
                d[key] = _paired(r, ref, lambda x, k=key: x[k])
        for j, maze in enumerate(ref["mazes"]):
            d[f"final/{maze}"] = _paired(r, ref, lambda x, j=j: [s[-1][j] for s in x["nsd_per_seed"]])
        for key in ("zero_shot", "own_stage"):
            for maze in ref[key]:
                if maze in r[key]:
                    d[f"{key}/{maze}"] = _paired(r, ref, lambda x, k=key, m=maze: x[k][m])
        out[f"{name} - {ref_name}"] = d
    return out


def rounded(tree, places: int = 3):
    """``tree`` with every float rounded to ``places`` decimals, for the printed and JSON read-out."""
    if isinstance(tree, float):
        return round(tree, places)
    if isinstance(tree, dict):
        return {k: rounded(v, places) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [rounded(v, places) for v in tree]
    return tree


def format_readout(rows: dict, diffs: dict, summary: dict | None = None) -> str:
    lines = []
    for name, r in rounded(rows).items():
        lines.append(f"== {name}: seeds {r['seeds']}, final average {r['final_average']}"
                     + ("" if r["final_success_average"] is None
                        else f", goal cell reached (% of episodes) {r['final_success_average']}"))
        for s, stage_rows in enumerate(np.asarray(r["nsd_per_seed"]).transpose(1, 0, 2), start=1):
            lines.append(f"  after stage {s}: " + "; ".join(
                f"{mz} " + ",".join(f"{v:.1f}" for v in stage_rows[:, j]) for j, mz in enumerate(r["mazes"])))
        lines.append("  zero-shot: " + "; ".join(f"{m} {v}" for m, v in r["zero_shot"].items()))
        lines.append("  progress per step at the start / end of the maze's own stage, per run dir: " + "; ".join(
            f"{m} " + ",".join(f"{s[m]:.3f}/{e[m]:.3f}" for s, e in zip(r["stage_start_progress"], r["stage_end_progress"]))
            for m in r["mazes"]))
    first = next(iter(rows), None)
    for name, keys in (summary or {}).items():
        lines.append(f"-- {name}, over its own seeds (mean ± 95% t, SD):")
        for k, v in keys.items():
            if k == "stage_spread":
                lines.append("  SD over seeds of the average after each stage: "
                             + " ".join(f"{x:.2f}" for x in v["sd_after_stage"])
                             + f"; correlation of the average before the last stage with its gain in it "
                               f"{v['last_gain_corr']:+.2f}")
                continue
            line = (f"  mean {k}: {v['mean']:.2f} (1 seed: no interval)" if v["n"] < 2 else
                    f"  mean {k}: {v['mean']:.2f} ± {v['ci95']:.2f}, SD {v['sd']:.2f} (n {v['n']})")
            if "variance_ratio_vs_first" in v and np.isfinite(v["variance_ratio_vs_first"]["ratio"]):
                f = v["variance_ratio_vs_first"]
                line += (f"; variance {first} / {name} {f['ratio']:.2f} on {f['df'][0]} and {f['df'][1]} df, "
                         f"one-sided F p {f['p_one_sided']:.4f}, Brown-Forsythe p {f['brown_forsythe_p']:.4f}")
            lines.append(line)
    for name, d in diffs.items():
        lines.append(f"-- {name}, paired by seed:")
        for k, v in d.items():
            spread = "(1 seed: no interval, no test)" if len(v["seeds"]) == 1 else f"± {v['ci95']:.2f}, p {v['p']:.3f}"
            lines.append(f"  {k}: {v['mean']:+.2f} {spread} (per seed {v['per_seed']})")
    return "\n".join(lines)


def _seed_list(text: str) -> list[int]:
    """`--seeds`' parser: "0,1,2" -> [0, 1, 2]."""
    try:
        seeds = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, e.g. 0,1,2; got {text!r}") from None
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"a seed repeats in {text!r}")
    return seeds


def main(argv=None):
    ap = argparse.ArgumentParser(allow_abbrev=False, description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("rows", nargs="+", help="NAME=RUN_DIR[,RUN_DIR...]; the first row is the reference")
    ap.add_argument("--start-iterations", type=int, default=5, help="iterations averaged at a stage's start and end")
    ap.add_argument("--stages", type=int, default=None,
                    help="read every row over its first N stages (rows cut short against rows that finished)")
    ap.add_argument("--out", type=Path, default=None, help="write the read-out as JSON here")
    ap.add_argument("--all-pairs", action="store_true", help="every row against every earlier row, not only the first")
    ap.add_argument("--seeds", type=_seed_list, default=None,
                    help="comma-separated seeds, e.g. 0,1,2: read every row over these only (each row must have "
                         "them all); a run directory's training progress stays the mean over all its seeds")
    a = ap.parse_args(argv)
    rows = {}
    try:
        for spec in a.rows:
            name, eq, dirs = spec.partition("=")
            if not eq or not name or not dirs:
                raise ValueError(f"a row is NAME=RUN_DIR[,RUN_DIR...], got {spec!r}")
            rows[name] = read_row([Path(p) for p in dirs.split(",")], a.start_iterations, a.stages)
            if a.seeds is not None:
                rows[name] = select_seeds(rows[name], a.seeds)
        diffs = compare(rows, a.all_pairs)
        summary = summarize(rows)
    except (ValueError, FileNotFoundError) as e:  # a missing seed or run, rows that cannot be paired
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_readout(rows, diffs, summary))
    if a.out:
        a.out.write_text(json.dumps({"start_iterations": a.start_iterations, "stages": a.stages, "seeds": a.seeds, "rows": rounded(rows),
                                      "summary": summary, "differences": diffs},
                                    indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
