"""Table 1 of the paper: baseline, DE, SC and DE+SC over several seeds, in Table 1's layout.

    python -m cdan_jax.run.table1 --preset smoke --seeds 0,1 --out runs/table1-smoke
    python -m cdan_jax.run.table1 --preset paper-gpu --seeds 0,1,2,3 --out runs/table1
    python -m cdan_jax.run.table1 --preset paper-gpu --stage-steps 10000000 ...   # a larger budget
    python -m cdan_jax.run.table1 --merge-seeds runs/de_s0 runs/de_s1 runs/de_s2 --out runs/table1

Each model is one `train.py`-equivalent run (seeds vmapped in one program) in
``OUT/<algo>/``, or seeds trained one run each and joined by ``--merge-seeds``;
``OUT/table1.md`` and ``OUT/table1.json`` gather SD per maze (Table 1's 2 m units), % NSD and
reward with the spread over seeds, the paper's rows beside them, and each model's NSD[stage, maze]
matrix.

Presets: train.py's (`cdan_jax.config.PRESETS`), among them ``paper-gpu``: the paper's budget
(1e6 env steps per stage, the authors' per-stage count) with GPU parallelism (1024 envs per seed;
only 9 iterations per stage, far fewer gradient steps than the authors'), and ``paper-cpu``: the
same budget with 64 envs, 16 minibatches and 10 epochs, about the authors' gradient steps per
stage. ``--set FIELD=VALUE`` overrides any setting (a train.py flag's name) for every model.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cdan_jax import runfiles
from cdan_jax.runfiles import model_dir_name
from cdan_jax.config import (ALGOS, PRESETS, RESUME_MAY_CHANGE, ConfigError, TrainConfig, apply_preset, flag_fields,
                             parse_override)
from cdan_jax.paper import TABLE1, TABLE1_MAZES, UNIT_M, table1_json
from cdan_jax.run.results import SUCCESS_NOTE, ci95_or_none, forgetting_percent_per_seed, success_summary


def resolve(preset: str, **overrides):
    """The preset (config.PRESETS, train.py's table) with the given settings (flat names) on top."""
    cfg = apply_preset(preset).replace(**{k: v for k, v in overrides.items() if v is not None}).validate()
    return cfg.with_absolute_curriculum()


def seed_forgetting(res: dict) -> list[float] | None:
    """A model's average forgetting (%) per seed, from its results.json's ``nsd_matrix_per_seed``
    (results.forgetting_percent_per_seed); None where that is missing or nothing can be forgotten
    yet. Computed here rather than read, so tables of results written before the field existed
    show it too."""
    m = res.get("nsd_matrix_per_seed")
    if m is None:
        return None
    f = forgetting_percent_per_seed(m)
    return None if f is None else f.tolist()


def paired_by_seed(results: dict[str, dict], per_seed=None, reference: str = "baseline") -> dict[str, dict]:
    """Each model's per-seed value minus the reference model's (the baseline unless said) on the
    same seed: the per-seed differences, their mean and the half-width of its 95% Student-t
    interval (None for one seed). The value is the average % NSD unless ``per_seed(res) -> list |
    None`` says otherwise (``seed_forgetting`` for forgetting); a model it gives None for is left out.

    Seeds are matched by their ids, over the seeds both models have, in the reference's order
    (a merge may list them in another order; a model with none in common is left out). Pairing by
    seed removes what a seed does to every model alike (its initial parameters and states and its
    maze draws; its evaluation's draws too since evaluation keys are per seed, `Trainer.seed_keys`),
    so the paired interval is the test of "beats the baseline", not the overlap of two intervals.

    A model evaluated over another number of stages than the reference is left out too: a
    partial run's "final" numbers are an earlier stage's (`unpaired_stages` says which).
    """
    per_seed = per_seed or (lambda res: res["average_nsd_percent_per_seed"])
    base = results.get(reference)
    if base is None or not base.get("seeds"):
        return {}
    values = {algo: per_seed(res) for algo, res in results.items()}  # once each: seed_forgetting is not free
    if values[reference] is None:
        return {}
    b = dict(zip(base["seeds"], values[reference]))
    paired = {}
    for algo, res in results.items():
        if algo == reference or values[algo] is None or stages_done(res) != stages_done(base):
            continue
        mine = dict(zip(res.get("seeds") or [], values[algo]))
        common = [seed for seed in base["seeds"] if seed in mine]
        if not common:
            continue
        d = np.asarray([mine[seed] for seed in common], np.float64) - np.asarray([b[seed] for seed in common], np.float64)
        hw = ci95_or_none(d)
        paired[algo] = {"seeds": common, "difference_per_seed": d.tolist(),
                        "difference_mean": float(d.mean()), "difference_ci95": hw,
                        "excludes_zero": None if hw is None else bool(abs(d.mean()) > hw)}
    return paired


def stages_done(res: dict) -> int:
    """How many stages a results.json evaluated (the rows of its NSD matrix; ``stages_done`` where
    it says so)."""
    return res.get("stages_done") or len(res["nsd_matrix"])


def unpaired_stages(results: dict[str, dict]) -> dict[str, str]:
    """Where the models were evaluated over different numbers of stages (a run cut short beside
    finished ones), every model's count, ``{"baseline": "7 of 7 stages", "sc": "5 of 7 stages"}``:
    ``paired_by_seed`` pairs only models of the same count, in every table. Empty where all agree."""
    counts = {algo: stages_done(res) for algo, res in results.items()}
    if len(set(counts.values())) < 2:
        return {}
    return {algo: f"{n} of {len(results[algo]['mazes'])} stages" for algo, n in counts.items()}


def paired_section(intro: str, first_column: str, paired: dict[str, dict]) -> list[str]:
    """Markdown lines of one paired table (``paired_by_seed``'s dict, keyed by the row's label):
    the intro, then per row the seeds, the differences, mean ± interval and whether it excludes 0."""
    lines = ["", intro, "", *runfiles.md_header([first_column, "seeds", "difference per seed", "mean difference",
                                                 "interval excludes 0"])]
    for label, p in paired.items():
        ci = p["difference_ci95"]
        lines.append(runfiles.md_row([
            label, ", ".join(map(str, p["seeds"])), ", ".join(f"{x:+.2f}" for x in p["difference_per_seed"]),
            f"{p['difference_mean']:+.2f}" + ("" if ci is None else f" ± {ci:.2f}"),
            "-" if p["excludes_zero"] is None else ("yes" if p["excludes_zero"] else "no")]))
    return lines


def row_dir(out: Path, name: str) -> Path:
    """A table row's directory: a model's own (`de+sc` -> `OUT/de_sc/`), or the one it is named by."""
    return runfiles.table1_row_dir(out, name, ALGOS)


def model_problem(out: Path, algo: str, res: dict, ref: tuple[str, dict] | None) -> str | None:
    """Why one row's results.json under ``out`` cannot share a table with the ``ref`` row (name,
    results; None for the first): a model's own directory holds another model's run, or it was
    evaluated on other mazes (its row and its pairing would mix them). None: it can. A row named
    by its directory (`runfiles.table1_rows`) may hold any model; its label names which."""
    if algo in ALGOS and res.get("algo", algo) != algo:
        return f"{row_dir(out, algo)} holds a {res['algo']} run, not {algo}"
    if "mazes" not in res:
        return f"{row_dir(out, algo) / 'results.json'} names no mazes"
    if ref is not None and res["mazes"] != ref[1]["mazes"]:
        return f"{algo} was evaluated on {res['mazes']}, {ref[0]} on {ref[1]['mazes']}"
    return None


def collect_problem(out: Path, results: dict[str, dict]) -> str | None:
    """Why the models' results.json under ``out`` cannot make one table (None: they can): the
    first `model_problem` of any model against the first."""
    ref = None
    for algo, res in results.items():
        problem = model_problem(out, algo, res, ref)
        if problem:
            return problem
        ref = ref or (algo, res)
    return None


def drop_other_rows(out: Path, results: dict[str, dict],
                    unreadable: dict[str, str]) -> tuple[dict[str, dict], list[str], list[str]]:
    """For ``--collect``: the rows named by their directories (not a model's own) that cannot share
    the table are left out, each with a line saying why, rather than stopping the table (a stray or
    half-copied run beside the models). Returns the rows kept, the unreadable lines of model
    directories only (those still stop it), and the lines about what was left out."""
    stop = [line for name, line in unreadable.items() if name in ALGOS]
    said = [f"left out the row {line.removeprefix('cannot read ')}" for name, line in unreadable.items()
            if name not in ALGOS]
    said += [f"left out {p}: named like the model, not its directory ({model_dir_name(p.name)}/), so it is no row"
             for p in runfiles.table1_misnamed(out, ALGOS)]
    models = {a: r for a, r in results.items() if a in ALGOS}
    ref = next(iter(models.items()), None)
    kept = dict(models)
    for name, res in results.items():
        if name in ALGOS:
            continue
        problem = model_problem(out, name, res, ref)
        if problem:
            said.append(f"left out the row {name}: {problem}")
        else:
            kept[name] = res
            ref = ref or (name, res)
    return {a: kept[a] for a in results if a in kept}, stop, said


def read_results(out: Path, algos=ALGOS, other_rows: bool = False) -> tuple[dict[str, dict], dict[str, str]]:
    """Each model's results.json under ``out`` (``out/<algo>/``, '+' as '_'), in ALGOS' order, then
    with ``other_rows`` every other subdirectory's that has one, named by the directory
    (`runfiles.table1_rows`), and, by row, a line for each that exists but cannot be read (a file
    cut or edited by hand)."""
    found, unreadable = {}, {}
    for a, sub in runfiles.table1_rows(out, ALGOS).items():
        f = sub / "results.json"
        if a in algos or (other_rows and a not in ALGOS):
            try:
                res = json.loads(f.read_text())
                if not isinstance(res, dict):
                    raise ValueError("not a JSON object")
                found[a] = res
            except (ValueError, OSError) as e:
                unreadable[a] = f"cannot read {f} ({str(e).splitlines()[0]})"
    return found, unreadable


def table_with_earlier_models(out: Path, results: dict[str, dict], this_call=()) -> tuple[dict[str, dict], list[str]]:
    """The models to table after this call trained ``results``: those, and each other model an
    earlier call left in ``out`` (Table 1 may land model by model, one call each), in ALGOS' order.
    ``this_call``: every model this call trains; one it has not reached yet is not tabled from
    its old directory (``--overwrite`` is about to replace it). Returns the models, and one line
    per earlier model: tabled, or left out and why (unreadable, another model's run, other mazes)."""
    earlier, unreadable = read_results(out, [a for a in ALGOS if a not in results and a not in this_call])
    said = list(unreadable.values())
    ref = next(iter(results.items()))
    table = dict(results)
    for a, res in earlier.items():
        problem = model_problem(out, a, res, ref)
        if problem:
            said.append(f"left out {a}, from an earlier call: {problem}")
        else:
            table[a] = res
            said.append(f"the table also holds {a} from {out}, trained by an earlier call")
    return {a: table[a] for a in ALGOS if a in table}, said


# not compared between a table's models: the model and its seeds (the pairing matches seeds), where
# and how the run executed (the curriculum's mazes are compared as results.json's maze list)
SETTINGS_NOT_COMPARED = ("algo", "seeds", "run_dir", "preset", "curriculum", "checkpoint_every",
                         "iterations_per_call", *RESUME_MAY_CHANGE)


def setting_differences(out: Path, algos) -> tuple[dict[str, dict[str, object]], list[str]]:
    """The settings in which the models' config.json under ``out`` differ (``{field: {algo:
    value}}``, flat names), and a line per model whose settings could not be compared (no or an
    unreadable config.json). A table assembled from several calls (``--collect``, model by model,
    ``--set`` on one call) may mix settings, and its rows then compare more than the models. Each
    config is read as a resume reads it (``TrainConfig.from_dict``: an older flat file, and a field
    it lacks at the value that run had), so files of two versions compare by what they trained."""
    if len(algos) < 2:
        return {}, []
    cfgs, unchecked = {}, []
    for a in algos:
        f = row_dir(out, a) / "config.json"
        if not f.is_file():
            unchecked.append(f"{a} (no config.json)")
            continue
        try:
            cfgs[a] = TrainConfig.from_dict(json.loads(f.read_text()))
        except (ValueError, TypeError) as e:  # ConfigError is a ValueError
            unchecked.append(f"{a} (cannot read {f.name}: {str(e).splitlines()[0]})")
    if len(cfgs) < 2:
        return {}, unchecked
    values = {a: {n: c.get(n) for n in flag_fields() if n not in SETTINGS_NOT_COMPARED} for a, c in cfgs.items()}
    names = next(iter(values.values()))
    return ({n: {a: v[n] for a, v in values.items()} for n in names
             if len({json.dumps(v[n]) for v in values.values()}) > 1}, unchecked)


def _row_label(algo: str, res: dict) -> str:
    """``de (ours)``, or ``de (ours; 3 of 7 stages)`` for a run that stopped before its last stage
    (its "final" numbers are that stage's). The count is `stages_done`'s, the one the pairing uses.
    A row named by its directory says which model it ran: ``de_sc_divrew (de+sc, ours)``."""
    done, total = stages_done(res), len(res["mazes"])
    ours = "ours" if algo in ALGOS else f"{res.get('algo', '?')}, ours"
    return f"{algo} ({ours}; {done} of {total} stages)" if done < total else f"{algo} ({ours})"


def write_table(out: Path, results: dict[str, dict]) -> dict:
    """OUT/table1.md and OUT/table1.json from each model's results.json dict; returns the JSON."""
    names = next(iter(results.values()))["mazes"]
    lines = ["# Table 1 (reproduction)", "",
             "Shortened distance (SD) per maze in 2 m units, % NSD and mean episode return; "
             "ours: mean over seeds, ± the 95% Student-t interval of the per-seed average NSD "
             "(no interval for one seed); % NSD with sampled actions "
             "(the authors' evaluation), % success (evaluation episodes that entered the goal cell, mean "
             "action, averaged over the mazes, ± its 95% interval where the results have it per seed) "
             "and average forgetting beside it: the mean over seeds of each "
             "seed's forgetting (a maze's best NSD from its own stage to the one before the last, minus "
             "its final NSD, averaged over the mazes trained before the last stage) ± its 95% interval. "
             f"Paper rows from Table 1. {SUCCESS_NOTE}", "",
             *runfiles.md_header(["model", *names, "% NSD", "% NSD sampled", "% success", "forgetting", "reward"])]
    dist = None
    try:
        from cdan_jax.env import mazes as mazes_lib
        from cdan_jax.env.distance import start_goal_distance
        cur = {m.name: start_goal_distance(m) / UNIT_M for m in mazes_lib.load_curriculum()}
        dist = [cur.get(n) for n in names]
    except Exception:
        pass
    if dist and all(d is not None for d in dist):
        lines.append(runfiles.sd_row_markdown("distance", dist, "-", "-", "-", "-", "-"))
    table = {}
    for algo, res in results.items():
        sds = [res["final"][n]["sd_units"] for n in names]
        ci = res.get("average_nsd_percent_ci95")
        n_seeds = len(res.get("seeds") or res.get("average_nsd_percent_per_seed") or [None])
        # one seed: no interval, and its std (ddof 0) is 0 by construction; an older results.json
        # of several seeds without the interval key shows the std it has
        spread = (f"± {ci:.2f}" if ci is not None else "(1 seed)" if n_seeds == 1
                  else f"(std {res['average_nsd_percent_std']:.2f})")
        samp = res.get("average_nsd_sampled_percent")
        fps = seed_forgetting(res)
        fg = None if fps is None else float(np.mean(fps))
        fci = None if fps is None else ci95_or_none(fps)
        succ, sci, succ_seeds = success_summary(res)
        lines.append(runfiles.sd_row_markdown(_row_label(algo, res), sds, f"{res['average_nsd_percent']:.2f} {spread}",
                                            runfiles.fmt(samp, 2), runfiles.fmt_interval(succ, sci, 1),
                                            runfiles.fmt_interval(fg, fci, 2), f"{res['mean_return']:.2f}"))
        table[algo] = {"algo": res.get("algo", algo), "sd_units": sds, "nsd_percent": res["average_nsd_percent"],
                       "nsd_percent_per_seed": res["average_nsd_percent_per_seed"],
                       "nsd_percent_std": res["average_nsd_percent_std"], "nsd_percent_ci95": ci,
                       "nsd_sampled_percent": samp, "success_percent": succ, "success_percent_ci95": sci,
                       "success_percent_per_seed": succ_seeds,
                       "forgetting_percent_per_seed": fps,
                       "forgetting_percent": fg, "forgetting_percent_ci95": fci,
                       "average_forgetting_percent_of_mean_matrix": res.get("average_forgetting_percent"),
                       "reward": res["mean_return"], "nsd_matrix": res["nsd_matrix"]}
    if tuple(names) == TABLE1_MAZES:  # the paper's numbers are for Table 1's seven mazes in this order
        for algo in results:
            if algo in TABLE1:
                row = TABLE1[algo]
                lines.append(runfiles.sd_row_markdown(f"{algo} (paper)", row.sd_units, f"{row.nsd_percent:.2f}",
                                                    "-", "-", "-", f"{row.reward:.2f}"))
    differ, unchecked = setting_differences(out, list(results))
    if differ:
        lines += ["", "The models were trained with different settings, so a difference between two rows is not the "
                  "models' alone: " + "; ".join(f"`{k}` " + ", ".join(f"{a} {json.dumps(v)}" for a, v in by.items())
                                                 for k, by in differ.items()) + "."]
    if unchecked:
        lines += ["", "Settings not compared for " + ", ".join(unchecked) + "."]
    paired = paired_by_seed(results)
    if paired:
        lines += paired_section("Paired against the baseline: each model's per-seed average % NSD minus the "
                                "baseline's on the same seed; mean ± the 95% Student-t interval of the differences:",
                                "model", paired)
    seed_sets = {algo: tuple(res.get("seeds") or ()) for algo, res in results.items()}
    if len(set(seed_sets.values())) > 1:  # pairs use the seeds both models have; say which each has
        lines += ["", "The models ran on different seeds, and each pair below uses the seeds both have: "
                  + "; ".join(f"{algo} {', '.join(map(str, seeds)) or '?'}" for algo, seeds in seed_sets.items()) + "."]
    unpaired = unpaired_stages(results)
    if unpaired:  # a partial run's "final" is an earlier stage: pair it with benchmarks/probes/shaft_readout.py --stages N
        lines += ["", "The models were evaluated over different numbers of stages, and only models of the same number are "
                  "paired, in every table here (a run cut short has its final numbers from an earlier stage): "
                  + "; ".join(f"{algo} {why}" for algo, why in unpaired.items()) + "."]
    order = list(results)  # each other pair once: the later model minus the earlier
    pairs = {f"{algo} - {ref}": p for i, ref in enumerate(order) if ref != "baseline"
             for algo, p in paired_by_seed(results, reference=ref).items() if order.index(algo) > i}
    if pairs:
        more = f"{len(pairs)} more comparison" + ("s, with no correction for their number: each" if len(pairs) > 1
                                                  else ", with no correction for the others: it")
        lines += paired_section(f"Every other pair of models, % NSD paired by seed the same way ({more} clears 0 by "
                                "chance one time in twenty):", "pair", {k.replace(" - ", " − "): p for k, p in pairs.items()})
    paired_fg = paired_by_seed(results, per_seed=seed_forgetting)
    if paired_fg:
        lines += paired_section("Forgetting paired against the baseline: each model's per-seed average forgetting "
                                "minus the baseline's on the same seed (points; positive: forgets more):",
                                "model", paired_fg)
    for algo, res in results.items():
        lines += ["", f"NSD[stage, maze] of {algo} (%, rows: after training stage i):", "",
                  *runfiles.nsd_matrix_markdown(res["nsd_matrix"], names)]
    (out / "table1.md").write_text("\n".join(lines) + "\n")
    payload = {"mazes": names, "models": table, "paired_vs_baseline": paired, "paired_other_pairs": pairs,
               "forgetting_paired_vs_baseline": paired_fg, "stages_evaluated": {algo: stages_done(res) for algo, res in results.items()},
               "settings_differ": differ,
               "settings_not_compared": unchecked,
               "paper": table1_json()}
    (out / "table1.json").write_text(json.dumps(payload, indent=2) + "\n")
    return payload


def print_table(out: Path) -> None:
    """The table as written to the console, then where its two files are."""
    print((out / "table1.md").read_text())
    print(f"table: {out / 'table1.md'} and {out / 'table1.json'}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="smoke", choices=sorted(PRESETS),
                   help="the settings every model starts from (default: smoke, on any device)")
    p.add_argument("--algos", default=",".join(ALGOS), help="comma-separated subset of " + ", ".join(ALGOS))
    p.add_argument("--seeds", default="0,1", help="comma-separated seeds (vmapped within each model; default: 0,1)")
    p.add_argument("--stage-steps", type=int, default=None, help="env steps per stage (a larger budget)")
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any setting for every model (repeatable): its field name, train.py's "
                        "flag without the dashes, '-' or '_' alike, e.g. --set healthy_reward=0")
    p.add_argument("--out", default="runs/table1",
                   help="output directory (one subdirectory per model; default: runs/table1)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--collect", action="store_true",
                   help="only rebuild table1.md/json from the results.json already in --out: each model's "
                        "directory, then any other subdirectory with one, as a row named by it")
    p.add_argument("--merge-seeds", nargs="+", default=None, metavar="RUN_DIR",
                   help="join finished runs of one model that differ only in their seeds into "
                        "OUT/<algo>/ (cdan_jax.run.merge), then rebuild the table as --collect does")
    args = p.parse_args(argv)
    if args.merge_seeds:
        from cdan_jax.run.merge import merge_seed_runs

        try:
            algo = json.loads((Path(args.merge_seeds[0]) / "config.json").read_text())["algo"]
            merge_seed_runs(args.merge_seeds, Path(args.out) / model_dir_name(algo))
        except (ValueError, OSError, KeyError) as e:  # ConfigError, ReportError, JSONDecodeError are ValueErrors
            print(f"error: --merge-seeds: {e}", file=sys.stderr)
            return 2
        args.collect = True
    if args.collect:
        out = Path(args.out)
        found, unreadable = read_results(out, other_rows=True)
        found, unreadable, left_out = drop_other_rows(out, found, unreadable)
        for line in left_out:
            print(line)
        if unreadable:
            print(f"error: --collect: {unreadable[0]}", file=sys.stderr)
            return 2
        if not found:
            print(f"error: no <algo>/results.json (or other row's) under {out}", file=sys.stderr)
            return 2
        problem = collect_problem(out, found)
        if problem:
            print(f"error: --collect: {problem}", file=sys.stderr)
            return 2
        write_table(out, found)
        print_table(out)
        return 0
    from cdan_jax.run.directory import check_run_dir
    from cdan_jax.run.loop import TrainingInterrupted, run_training

    out = Path(args.out)
    algos = [a for a in args.algos.split(",") if a]
    unknown = [a for a in algos if a not in ALGOS]
    if unknown or not algos:  # named by this flag (the config's own check would say --algo)
        print(f"error: --algos takes a comma-separated subset of {', '.join(ALGOS)}; got {args.algos!r}",
              file=sys.stderr)
        return 2
    try:
        seeds = tuple(int(s) for s in args.seeds.split(","))
        extra = dict(parse_override(s) for s in args.set)
        flags = {k: v for k, v in dict(stage_steps=args.stage_steps, num_envs=args.num_envs,
                                       eval_episodes=args.eval_episodes).items() if v is not None}
        cfgs = {a: resolve(args.preset, **{**extra, **flags, "algo": a, "seeds": seeds,
                                           "run_dir": str(out / model_dir_name(a))}) for a in algos}
        for a in algos:
            check_run_dir(Path(cfgs[a].run_dir), overwrite=args.overwrite)
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    results, said = {}, []
    for a in algos:
        print(f"=== {a}: {cfgs[a].num_envs} envs x {len(seeds)} seeds, {cfgs[a].stage_steps_text()}", flush=True)
        try:
            results[a] = run_training(cfgs[a], Path(cfgs[a].run_dir), overwrite=args.overwrite)
        except TrainingInterrupted as e:
            print(str(e), file=sys.stderr)
            return 130
        table, said = table_with_earlier_models(out, results, this_call=algos)
        write_table(out, table)
    # the models an earlier call left here: tabled beside this call's, or why not. Rows named by their
    # directories are --collect's alone: a training call tables the models' own directories only
    for line in said:
        print(line)
    print_table(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
