"""Issue 10's main comparison: each CDAN model against the baseline over every committed seed set of
the whole curriculum at the `gpu` preset, paired by seed, set by set and pooled.

    python benchmarks/probes/main_comparison.py [--out benchmarks/results/cdan_probes/main_comparison]

`SEED_SETS` is the one list of which runs are pooled. A new seed set (a device call of three
seeds per model, unpacked with `unpack_table1.sh`) is added there, and the script is run again. It
writes OUT.md and OUT.json. A list that would pool wrongly is refused with the set and the run it
concerns: a seed or set name that repeats, a run named for no model, a set without a baseline, a
`run_devices` entry that says nothing, or a run that is not its model's whole curriculum at the
`gpu` preset on the set's seeds (or ran on another card than the one named for it).

Read-outs, paired by seed within each set by Table 1's own rule (`cdan_jax.run.table1.paired_by_seed`),
then pooled by joining the sets' per-seed differences:
- `final_average`: the 7-maze average % NSD after the last stage (mean action), the one that
  decides "beats the baseline";
- `final_success_average`: the % of evaluation episodes that entered the goal cell after the last
  stage, averaged over the mazes. It is pooled only over the sets whose results.json keep it per
  seed (from 10e7967 on), and is a second read-out.
Each difference is model − baseline on the same seed, with the 95% Student-t half-width and the
paired t-test's two-sided p. The sets ran at different commits, in different sessions, on H100s
and H200s; each set's README names its commit and device. They are pooled as their registrations
said, on those sessions' checks that the trainer was unchanged (a `trainer_fingerprint.py`
comparison where the README gives one). The two runs of a pair ran on one device kind, except
where a set's `run_devices` says otherwise (the device tool gives whichever card it has). Where
any pair is split so, the pooled row is followed by one over the pairs on one card only.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.probes.shaft_readout import final_success_per_seed, paired_p
from cdan_jax.run.results import ci95_or_none
from cdan_jax.run.table1 import paired_by_seed, stages_done
from cdan_jax.runfiles import md_header, md_row, write_text_atomic

RESULTS = Path(__file__).resolve().parents[1] / "results"
MODELS = ("de", "sc", "de+sc")
REFERENCE = "baseline"
PRESET = "gpu"
READOUTS = {  # name -> results.json dict -> [S] per-seed values, or None where the file lacks them
    "final_average": lambda res: res["average_nsd_percent_per_seed"],
    "final_success_average": lambda res: final_success_per_seed(res, None),
}


@dataclass(frozen=True)
class SeedSet:
    """One seed set: ``runs[model]`` is each model's run directory under benchmarks/results/ on these
    seeds (a device call each, not always of one session). ``device`` is the card the set's runs came
    on; ``run_devices[model]`` overrides it for a run that came on another (the device tool gives
    whichever card it has), and the table names both cards for that pair."""
    name: str
    seeds: tuple[int, ...]
    device: str
    runs: dict = field(default_factory=dict)
    run_devices: dict = field(default_factory=dict)

    def device_of(self, model: str) -> str:
        """The card ``model``'s run came on, which its environment.jsonl must name."""
        return self.run_devices.get(model, self.device)

    def split(self, model: str) -> bool:
        """Whether ``model`` and the baseline it pairs with came on different cards."""
        return self.device_of(model) != self.device_of(REFERENCE)

    def pair_device(self, model: str) -> str:
        """The card(s) of ``model`` and the baseline it pairs with: one name, or 'baseline X, model Y'."""
        ref, own = self.device_of(REFERENCE), self.device_of(model)
        return f"{REFERENCE} {ref}, {model} {own}" if self.split(model) else ref


SEED_SETS = (
    SeedSet("Table 1", (0, 1, 2), "H200", {
        "baseline": "table1_gpu_raw/baseline", "de": "table1_gpu_raw/de", "sc": "table1_gpu_raw/sc",
        "de+sc": "table1_gpu_raw/de_sc"}),
    SeedSet("probe 100-102", (100, 101, 102), "H200", {
        "baseline": "cdan_probes/decost_gpu_h200_s100_102/baseline", "de": "cdan_probes/decost_gpu_h200_s100_102/de",
        "de+sc": "cdan_probes/desc_gpu_h200_s100_102/de_sc", "sc": "cdan_probes/sc_gpu_s100_102/sc"},
        run_devices={"sc": "H100"}),  # registered to pair with the H200 baseline; the call came on an H100
    SeedSet("probe 103-105", (103, 104, 105), "H100", {
        "baseline": "cdan_probes/seeds_gpu_h100_s103_105/baseline", "sc": "cdan_probes/seeds_gpu_h100_s103_105/sc",
        "de+sc": "cdan_probes/seeds_gpu_h100_s103_105/de_sc", "de": "cdan_probes/seeds_gpu_h100_s103_105/de"},
        run_devices={"de": "H200"}),  # registered to pair with the H100 baseline; the call came on an H200
    SeedSet("probe 106-108", (106, 107, 108), "H100", {
        "baseline": "cdan_probes/seeds_gpu_s106_108/baseline", "de+sc": "cdan_probes/seeds_gpu_s106_108/de_sc",
        "sc": "cdan_probes/seeds_gpu_s106_108/sc", "de": "cdan_probes/seeds_gpu_s106_108/de"},
        run_devices={"de": "H200"}),  # as for 103-105
)


def check_sets(sets) -> None:
    """ValueError for a list that would pool wrongly: a repeated set name or seed (pooling joins
    the sets' seeds), a run named for no model, a set with models but no baseline, or a
    ``run_devices`` entry for no run of the set, empty (it would match any card) or equal to the set's
    own device (it would say nothing)."""
    names = [s.name for s in sets]
    if len(set(names)) != len(names):
        raise ValueError(f"seed set names repeat: {names}")
    seen: dict[int, str] = {}
    for s in sets:
        unknown = set(s.runs) - {REFERENCE, *MODELS}
        if unknown:
            raise ValueError(f"seed set {s.name!r}: runs named {sorted(unknown)}, not one of {[REFERENCE, *MODELS]}")
        if s.runs and REFERENCE not in s.runs:
            raise ValueError(f"seed set {s.name!r} has {sorted(s.runs)} but no {REFERENCE} to pair them with")
        if set(s.run_devices) - set(s.runs):
            raise ValueError(f"seed set {s.name!r}: run_devices names {sorted(set(s.run_devices) - set(s.runs))}, "
                             "which it has no run of")
        odd = {m: d for m, d in s.run_devices.items() if not d or d == s.device}
        if odd:
            raise ValueError(f"seed set {s.name!r}: run_devices {odd} is empty or the set's own device {s.device!r}")
        for seed in s.seeds:
            if seed in seen:
                raise ValueError(f"seed {seed} is in both {seen[seed]!r} and {s.name!r}: a seed is pooled once")
            seen[seed] = s.name


def read_run(s: SeedSet, model: str, root: Path) -> dict:
    """One model's results.json in a seed set, checked: its algo, its seeds, the `gpu` preset, the
    run's device (``SeedSet.device_of``) where environment.jsonl records it, and every stage of its
    curriculum evaluated (a run cut short has an earlier stage's "final")."""
    where = f"seed set {s.name!r}, {model}: {root / s.runs[model]}"
    path = root / s.runs[model] / "results.json"
    if not path.is_file():
        raise ValueError(f"{where}: no results.json")
    res = json.loads(path.read_text())
    cfg_path = path.parent / "config.json"
    preset = json.loads(cfg_path.read_text()).get("preset") if cfg_path.is_file() else None
    if res.get("algo", model) != model:
        raise ValueError(f"{where}: holds a {res['algo']} run")
    if tuple(res["seeds"]) != s.seeds:
        raise ValueError(f"{where}: seeds {res['seeds']}, but the set names {list(s.seeds)}")
    if preset != PRESET:
        raise ValueError(f"{where}: trained with the {preset!r} preset, not {PRESET!r}")
    env = path.parent / "environment.jsonl"  # one line per start; older runs have none
    devices = {json.loads(line).get("device", "") for line in env.read_text().splitlines() if line.strip()} \
        if env.is_file() else set()
    if any(s.device_of(model) not in d for d in devices):
        raise ValueError(f"{where}: ran on {sorted(devices)}, but the set names {s.device_of(model)}")
    if stages_done(res) != len(res["mazes"]):
        raise ValueError(f"{where}: {stages_done(res)} of {len(res['mazes'])} stages evaluated; "
                         "only whole curricula are pooled")
    return res


def _stats(d) -> dict:
    """Per-seed differences [n] -> the mean, the 95% t half-width and the paired p (None where
    undefined: one seed, or no spread)."""
    d = np.asarray(d, np.float64)
    p = paired_p(d)
    return {"per_seed": d.tolist(), "mean": float(d.mean()), "ci95": ci95_or_none(d),
            "p": None if not np.isfinite(p) else p}


def model_comparison(model: str, sets, root: Path) -> dict:
    """Per set and pooled, for one model: the sets that have it, each read-out's per-seed
    differences (model − baseline, paired within the set) and their statistics."""
    used = [s for s in sets if model in s.runs]
    per_set, mazes = {}, None
    for s in used:
        res = {m: read_run(s, m, root) for m in (REFERENCE, model)}
        for m, r in res.items():
            if mazes is not None and r["mazes"] != mazes:
                raise ValueError(f"seed set {s.name!r}, {m}: mazes {r['mazes']}, others {mazes}")
            mazes = r["mazes"]
        entry = {"seeds": list(s.seeds), "device": s.pair_device(model), "runs": {m: s.runs[m] for m in res}}
        for key, values in READOUTS.items():
            paired = paired_by_seed(res, per_seed=values).get(model)
            if paired is not None and paired["seeds"] != list(s.seeds):
                raise ValueError(f"seed set {s.name!r}: {model} and {REFERENCE} pair on {paired['seeds']} only")
            entry[key] = None if paired is None else {"seeds": paired["seeds"], **_stats(paired["difference_per_seed"])}
        per_set[s.name] = entry
    split = {s.name for s in used if s.split(model)}
    return {"sets": per_set, "pooled": _pool(per_set),
            **({"pooled_one_card": _pool({n: e for n, e in per_set.items() if n not in split})} if split else {})}


def _pool(per_set: dict) -> dict:
    """Each read-out's per-seed differences joined over the sets that have it, with their statistics."""
    pooled = {}
    for key in READOUTS:
        have = [name for name, e in per_set.items() if e[key] is not None]
        if have:
            pooled[key] = {"sets": have, "seeds": [x for n in have for x in per_set[n][key]["seeds"]],
                           **_stats([x for n in have for x in per_set[n][key]["per_seed"]])}
    return pooled


def _interval(d: dict) -> str:
    return f"{d['mean']:+.2f}" + ("" if d["ci95"] is None else f" ± {d['ci95']:.2f}")


def _p(d: dict) -> str:
    return "-" if d["p"] is None else f"{d['p']:.2f}"


def format_markdown(result: dict) -> str:
    lines = ["# The main comparison: each CDAN model against the baseline, paired by seed",
             "", "Generated by `python benchmarks/probes/main_comparison.py` (its `SEED_SETS` lists the runs);"
             " do not edit by hand. Whole curriculum, `gpu` preset, mean action. Differences are model −"
             " baseline on the same seed: mean ± the 95% Student-t half-width, and the paired t-test's p.",
             "", "## Final 7-maze average % NSD", "",
             *md_header(["model", "seed set", "device", "difference per seed", "mean ± 95% t", "p"])]
    for model, r in result["models"].items():
        if not r["sets"]:
            lines.append(md_row([f"`{model}`", "no seed set", "", "", "", ""]))
        for name, s in r["sets"].items():
            d = s["final_average"]
            lines.append(md_row([f"`{model}`", name, s["device"], ", ".join(f"{x:+.2f}" for x in d["per_seed"]),
                                 _interval(d), _p(d)]))
        for which, label in (("pooled", "**pooled, {n} seeds**"),
                             ("pooled_one_card", "pooled, the {n} seeds whose pair ran on one card")):
            d = r.get(which, {}).get("final_average")
            if which in r and not d:  # every pair split: say so, not a silent absence
                lines.append(md_row([f"`{model}`", "pooled on one card: no pair ran on one card", "", "", "", ""]))
            if d:
                below = sum(x < 0 for x in d["per_seed"])
                span = "" if d["ci95"] is None else f" ({d['mean'] - d['ci95']:+.2f} to {d['mean'] + d['ci95']:+.2f})"
                bold = (lambda t: f"**{t}**") if which == "pooled" else (lambda t: t)
                lines.append(md_row([bold(f"`{model}`"), label.format(n=len(d["seeds"])), "",
                                     f"below the baseline on {below} of {len(d['seeds'])}",
                                     f"{bold(_interval(d))}{span}", _p(d)]))
    lines += ["", "## % of evaluation episodes that entered the goal cell (second read-out)", "",
              "Only the seed sets whose results.json keep it per seed.", "",
              *md_header(["model", "seed sets", "seeds", "difference per seed (points)", "mean ± 95% t", "p"])]
    for model, r in result["models"].items():
        for which, suffix in (("pooled", ""), ("pooled_one_card", " (the pairs on one card)")):
            d = r.get(which, {}).get("final_success_average")
            if which != "pooled" and d and d["sets"] == r["pooled"]["final_success_average"]["sets"]:
                continue  # the split pairs keep no rate: the same row again
            if d:
                lines.append(md_row([f"`{model}`{suffix}", ", ".join(d["sets"]), str(len(d["seeds"])),
                                     ", ".join(f"{x:+.1f}" for x in d["per_seed"]), _interval(d), _p(d)]))
    return "\n".join(lines) + "\n"


def main(argv=None, sets=SEED_SETS, root: Path = RESULTS) -> dict:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS / "cdan_probes" / "main_comparison",
                    help="OUT.md and OUT.json are written")
    a = ap.parse_args(argv)
    check_sets(sets)
    result = {"reference": REFERENCE, "models": {m: model_comparison(m, sets, root) for m in MODELS}}
    write_text_atomic(a.out.with_suffix(".json"), json.dumps(result, indent=2, allow_nan=False) + "\n")
    md = format_markdown(result)
    write_text_atomic(a.out.with_suffix(".md"), md)
    print(md)
    return result


if __name__ == "__main__":
    main()
