"""cdan_jax.run.merge: runs of one model that differ only in their seeds, joined into one run dir."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from cdan_jax.analysis import rundir
from cdan_jax.config import ConfigError, apply_preset
from cdan_jax.run import table1
from cdan_jax.run.merge import merge_seed_runs
from cdan_jax.run.results import write_results

MAZES = ("line", "corner1")
STAGES, EPISODES, T = 2, 3, 4
KEYS = ("sd_m", "sd_units", "nsd", "success_rate", "mean_return", "mean_length", "nsd_sampled")


def stage_eval(seeds, stage: int) -> dict[str, np.ndarray]:
    """Every array of one stage's eval file, each entry naming its seed, stage and maze (and episode)."""
    s = np.asarray(seeds, np.float32)[:, None]
    m = np.arange(len(MAZES), dtype=np.float32)[None, :]
    ev = {k: s * 100 + stage * 10 + m + 0.001 * i for i, k in enumerate(KEYS)}  # [S, mazes]
    traj = (s[:, :, None, None, None] * 1000 + stage * 100 + m[:, :, None, None, None]
            + np.zeros((len(seeds), len(MAZES), EPISODES, T, 2), np.float32))
    return {**ev, "trajectories": traj, "final_xy": traj[..., -1, :],
            "lengths": np.full((len(seeds), len(MAZES), EPISODES), 10 + stage, np.int32), "mazes": np.array(MAZES)}


def fake_run(d: Path, seeds, algo="de", stages=STAGES, **changes) -> Path:
    d.mkdir(parents=True)
    cfg = apply_preset("smoke").replace(algo=algo, seeds=tuple(seeds), run_dir=str(d), **changes)  # env fields flat too
    (d / "config.json").write_text(cfg.to_json() + "\n")
    (d / "eval").mkdir()
    evals = []
    for i in range(1, stages + 1):
        arrays = stage_eval(seeds, i)
        np.savez_compressed(d / "eval" / f"stage_{i}.npz", **arrays)
        evals.append({k: arrays[k] for k in KEYS})
    # as the loop writes it: trajectories per seed, the maze names and the open room once
    traj = stage_eval(seeds, 99)["trajectories"]
    np.savez_compressed(d / "eval" / "diversity.npz", trajectories=traj, labels=np.array(MAZES),
                        room=np.array(MAZES[0]))
    write_results(d, MAZES, evals, cfg)
    return d


def test_merged_run_equals_one_run_of_all_seeds(tmp_path):
    a = fake_run(tmp_path / "s0", [0])
    b = fake_run(tmp_path / "s12", [1, 2])
    whole = fake_run(tmp_path / "whole", [0, 1, 2])  # what one vmapped run of the three seeds writes
    res = merge_seed_runs([a, b], tmp_path / "merged")
    want = json.loads((whole / "results.json").read_text())
    assert res == want == json.loads((tmp_path / "merged" / "results.json").read_text())
    assert res["seeds"] == [0, 1, 2] and res["average_nsd_percent_ci95"] is not None
    for name in [f"stage_{i}.npz" for i in range(1, STAGES + 1)] + ["diversity.npz"]:
        # every array, seed axis in the order given; the maze names (mazes, labels) kept once
        with np.load(tmp_path / "merged" / "eval" / name) as z, np.load(whole / "eval" / name) as w:
            assert sorted(z.files) == sorted(w.files)
            for k in w.files:
                np.testing.assert_array_equal(z[k], w[k])
    cfg = json.loads((tmp_path / "merged" / "config.json").read_text())
    assert cfg["seeds"] == [0, 1, 2] and cfg["run_dir"] == str(tmp_path / "merged")
    src = json.loads((tmp_path / "merged" / "merged_from.json").read_text())
    assert [s["seeds"] for s in src] == [[0], [1, 2]] and all(len(s["config_sha256"]) == 64 for s in src)
    run = rundir.load_run(tmp_path / "merged")  # the report reads it as a run directory
    assert run.seeds == [0, 1, 2] and "no metrics.jsonl: the training curves are empty" in run.notes


def test_merge_refuses_what_is_not_one_model(tmp_path):
    a = fake_run(tmp_path / "a", [0])
    with pytest.raises(ConfigError, match="learning_rate"):
        merge_seed_runs([a, fake_run(tmp_path / "b", [1], learning_rate=1e-3)], tmp_path / "m1")
    with pytest.raises(ConfigError, match="algo"):
        merge_seed_runs([a, fake_run(tmp_path / "c", [1], algo="sc")], tmp_path / "m2")
    with pytest.raises(ConfigError, match="share a seed"):
        merge_seed_runs([a, fake_run(tmp_path / "d", [0, 3])], tmp_path / "m3")
    with pytest.raises(ConfigError, match="different numbers of stages"):
        merge_seed_runs([a, fake_run(tmp_path / "e", [4], stages=1)], tmp_path / "m4")
    # two runs stopped after stage 1 of 2: the same count, but not finished
    with pytest.raises(ConfigError, match=r"stopped after stage 1 of 2: --merge-seeds joins finished runs"):
        merge_seed_runs([fake_run(tmp_path / "p1", [6], stages=1), fake_run(tmp_path / "p2", [7], stages=1)],
                        tmp_path / "m6")
    # a stage's file missing in between: paired by position, stage 2 of one run would meet stage 3 of the other
    gap = fake_run(tmp_path / "g", [8], stages=3)
    (gap / "eval" / "stage_2.npz").unlink()
    with pytest.raises(ConfigError, match=r"g: eval/ lacks stage 2's evaluation \(stage_2.npz\)"):
        merge_seed_runs([a, gap], tmp_path / "m7")
    assert not (tmp_path / "m6").exists() and not (tmp_path / "m7").exists()
    ok = fake_run(tmp_path / "f", [5], stall_timeout_s=600.0)  # when a run gives up is not the model
    merge_seed_runs([a, ok], tmp_path / "m5")
    with pytest.raises(ConfigError, match="not empty"):
        merge_seed_runs([a, ok], tmp_path / "m5")


def test_table1_merge_seeds_cli_builds_the_table(tmp_path, capsys):
    out = tmp_path / "t1"
    base = fake_run(out / "baseline", [0, 1, 2], algo="baseline")
    runs = [fake_run(tmp_path / f"de_s{s}", [s]) for s in (0, 1, 2)]
    assert table1.main(["--merge-seeds", *map(str, runs), "--out", str(out)]) == 0
    t = json.loads((out / "table1.json").read_text())
    assert list(t["models"]) == ["baseline", "de"]
    want = json.loads((base / "results.json").read_text())["average_nsd_percent_per_seed"]
    # the fake de seed s has the baseline's NSD on seed s (same arrays): every paired difference is 0
    assert t["models"]["de"]["nsd_percent_per_seed"] == want
    assert t["paired_vs_baseline"]["de"]["difference_per_seed"] == [0.0, 0.0, 0.0]
    assert table1.main(["--merge-seeds", str(runs[0]), "--out", str(tmp_path / "x")]) == 2
    assert "two or more" in capsys.readouterr().err
    (runs[1] / "eval" / "stage_2.npz").write_bytes(b"cut short")  # a killed run's half-written file
    assert table1.main(["--merge-seeds", *map(str, runs), "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert f"cannot read {runs[1] / 'eval' / 'stage_2.npz'}" in err and len(err.strip().splitlines()) == 1


def test_table1_collect_refuses_another_models_run_and_other_mazes_and_marks_a_partial_one(tmp_path, capsys):
    out = tmp_path / "t1"
    fake_run(out / "baseline", [0], algo="baseline")
    fake_run(out / "sc", [0], algo="baseline")  # a baseline run copied into sc/
    assert table1.main(["--collect", "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"error: --collect: {out / 'sc'} holds a baseline run, not sc\n"
    import shutil

    shutil.rmtree(out / "sc")
    fake_run(out / "sc", [0], algo="sc", stages=1)  # stopped after stage 1 of 2
    assert table1.main(["--collect", "--out", str(out)]) == 0
    rows = [r for r in (out / "table1.md").read_text().splitlines() if "(ours" in r]
    assert [r.split(" | ")[0] for r in rows] == ["| baseline (ours)", "| sc (ours; 1 of 2 stages)"]
    # its "final" is stage 1's: paired with the baseline's stage 2 it would read as a cost
    md = (out / "table1.md").read_text()
    t = json.loads((out / "table1.json").read_text())
    assert t["paired_vs_baseline"] == {} and t["forgetting_paired_vs_baseline"] == {}
    assert t["stages_evaluated"] == {"baseline": 2, "sc": 1}
    assert "Paired against the baseline" not in md
    assert "from an earlier stage): baseline 2 of 2 stages; sc 1 of 2 stages." in md
    # a results.json from before the "stages_done" key: its NSD matrix's rows count, in the label too
    res = json.loads((out / "sc" / "results.json").read_text())
    assert res.pop("stages_done") == 1 and len(res["nsd_matrix"]) == 1
    (out / "sc" / "results.json").write_text(json.dumps(res))
    assert table1.main(["--collect", "--out", str(out)]) == 0
    rows = [r for r in (out / "table1.md").read_text().splitlines() if "(ours" in r]
    assert [r.split(" | ")[0] for r in rows] == ["| baseline (ours)", "| sc (ours; 1 of 2 stages)"]
    assert json.loads((out / "table1.json").read_text())["stages_evaluated"] == {"baseline": 2, "sc": 1}
    fake_run(out / "de", [0], algo="de", stages=1)  # two partial runs of one length pair with each other
    assert table1.main(["--collect", "--out", str(out)]) == 0
    t = json.loads((out / "table1.json").read_text())
    assert t["stages_evaluated"] == {"baseline": 2, "de": 1, "sc": 1} and list(t["paired_other_pairs"]) == ["sc - de"]
    shutil.rmtree(out / "baseline")  # no baseline: a pair of other models left out is named all the same
    fake_run(out / "de_sc", [0], algo="de+sc")
    assert table1.main(["--collect", "--out", str(out)]) == 0
    t = json.loads((out / "table1.json").read_text())
    assert list(t["paired_other_pairs"]) == ["sc - de"] and t["paired_vs_baseline"] == {}
    assert "de 1 of 2 stages; sc 1 of 2 stages; de+sc 2 of 2 stages." in (out / "table1.md").read_text()
    for a in ("de", "de_sc"):
        shutil.rmtree(out / a)
    fake_run(out / "baseline", [0], algo="baseline")
    capsys.readouterr()
    res = json.loads((out / "sc" / "results.json").read_text())
    (out / "sc" / "results.json").write_text(json.dumps(dict(res, mazes=["line", "square1"])))
    assert table1.main(["--collect", "--out", str(out)]) == 2
    assert capsys.readouterr().err == ("error: --collect: sc was evaluated on ['line', 'square1'], "
                                       "baseline on ['line', 'corner1']\n")


def test_table1_of_one_model_keeps_the_models_an_earlier_call_left(tmp_path, monkeypatch, capsys):
    """Table 1 may land model by model: `table1 --algos sc` into a directory that holds an earlier
    call's baseline tables both and pairs them (it wrote sc alone, and the pairing was lost); an
    earlier model evaluated on other mazes is left out of the table, not mixed in."""
    from cdan_jax.run import loop

    out = tmp_path / "t1"
    fake_run(out / "baseline", [0, 1], algo="baseline")

    def fake_training(cfg, run_dir, overwrite=False):  # what run_training leaves: results.json, returned
        if overwrite:
            import shutil

            shutil.rmtree(run_dir)
        fake_run(Path(run_dir), cfg.seeds, algo=cfg.algo)
        return json.loads((Path(run_dir) / "results.json").read_text())

    monkeypatch.setattr(loop, "run_training", fake_training)
    assert table1.main(["--preset", "smoke", "--algos", "sc", "--seeds", "0,1", "--out", str(out)]) == 0
    t = json.loads((out / "table1.json").read_text())
    assert list(t["models"]) == ["baseline", "sc"]
    assert t["paired_vs_baseline"]["sc"]["seeds"] == [0, 1]  # fake_run's sc and baseline are equal per seed
    assert t["paired_vs_baseline"]["sc"]["difference_per_seed"] == [0.0, 0.0]
    assert f"the table also holds baseline from {out}, trained by an earlier call" in capsys.readouterr().out
    # an earlier model on other mazes is left out, and said so; a compatible one still shares the table
    fake_run(out / "de", [0, 1], algo="de")
    res = json.loads((out / "baseline" / "results.json").read_text())
    (out / "baseline" / "results.json").write_text(json.dumps(dict(res, mazes=["line", "square1"])))
    assert table1.main(["--preset", "smoke", "--algos", "sc", "--seeds", "0,1", "--out", str(out), "--overwrite"]) == 0
    assert list(json.loads((out / "table1.json").read_text())["models"]) == ["de", "sc"]
    said = capsys.readouterr().out
    assert ("left out baseline, from an earlier call: baseline was evaluated on ['line', 'square1'], sc on "
            "['line', 'corner1']") in said and f"the table also holds de from {out}" in said
    # one cut by hand: skipped with a line, not a traceback after the training
    (out / "baseline" / "results.json").write_text('{"algo": "base')
    assert table1.main(["--preset", "smoke", "--algos", "sc", "--seeds", "0,1", "--out", str(out), "--overwrite"]) == 0
    assert f"cannot read {out / 'baseline' / 'results.json'}" in capsys.readouterr().out
    assert table1.main(["--collect", "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith(f"error: --collect: cannot read {out / 'baseline' / 'results.json'} (")
    # --overwrite of two models: the second's old run is not tabled beside the first's new one
    import shutil

    shutil.rmtree(out / "baseline")
    fake_run(out / "baseline", [0, 1], algo="baseline")
    seen = []

    def training_that_records_the_table(cfg, run_dir, overwrite=False):
        if (out / "table1.json").is_file():
            seen.append(list(json.loads((out / "table1.json").read_text())["models"]))
        return fake_training(cfg, run_dir, overwrite)

    monkeypatch.setattr(loop, "run_training", training_that_records_the_table)
    (out / "table1.json").unlink()
    assert table1.main(["--preset", "smoke", "--algos", "baseline,sc", "--seeds", "0,1", "--out", str(out),
                        "--overwrite"]) == 0
    assert seen == [["baseline", "de"]]  # after baseline: de (earlier call) beside it, not sc's old run
    assert list(json.loads((out / "table1.json").read_text())["models"]) == ["baseline", "de", "sc"]


def test_table1_names_the_settings_its_models_differ_in(tmp_path):
    """A table assembled from several calls may mix settings (`--set` on one call): the table says
    which, with each model's value. Seeds, run directories and how a run executed are not
    settings of the comparison. A config.json of an older version (flat env fields, a field it
    lacks) is read as a resume reads it, so it compares by what it trained."""
    from cdan_jax.config import LEGACY_DEFAULTS

    out = tmp_path / "t1"
    fake_run(out / "baseline", [0, 1], algo="baseline")
    fake_run(out / "sc", [0, 1], algo="sc", stall_timeout_s=1234.0, checkpoint_every=7)
    assert table1.main(["--collect", "--out", str(out)]) == 0
    t = json.loads((out / "table1.json").read_text())
    assert t["settings_differ"] == {} and t["settings_not_compared"] == []
    assert "different settings" not in (out / "table1.md").read_text()
    fake_run(out / "de", [2], algo="de", memory_eviction="ring", entropy_coef=0.01, episode_length=123)
    # de's config.json as an older version wrote it: env fields flat, one field it did not have yet
    cfg = json.loads((out / "de" / "config.json").read_text())
    legacy_field, legacy_value = next(iter(LEGACY_DEFAULTS.items()))
    flat = {**{k: v for k, v in cfg.items() if k not in ("env", legacy_field)}, **cfg["env"]}
    (out / "de" / "config.json").write_text(json.dumps(flat))
    assert table1.main(["--collect", "--out", str(out)]) == 0
    differ = json.loads((out / "table1.json").read_text())["settings_differ"]
    base = json.loads((out / "baseline" / "config.json").read_text())
    expect = {"memory_eviction": {"baseline": base["memory_eviction"], "de": "ring", "sc": base["memory_eviction"]},
              "entropy_coef": {"baseline": base["entropy_coef"], "de": 0.01, "sc": base["entropy_coef"]},
              "episode_length": {"baseline": base["env"]["episode_length"], "de": 123, "sc": base["env"]["episode_length"]}}
    if base[legacy_field] != legacy_value:  # the older run trained with the value it had then
        expect[legacy_field] = {"baseline": base[legacy_field], "de": legacy_value, "sc": base[legacy_field]}
    assert differ == expect
    md = (out / "table1.md").read_text()
    assert f'`memory_eviction` baseline "{base["memory_eviction"]}", de "ring", sc "{base["memory_eviction"]}"' in md
    (out / "sc" / "config.json").unlink()
    assert table1.main(["--collect", "--out", str(out)]) == 0
    t = json.loads((out / "table1.json").read_text())
    assert t["settings_not_compared"] == ["sc (no config.json)"] and "sc" not in t["settings_differ"]["memory_eviction"]
    assert "Settings not compared for sc (no config.json)." in (out / "table1.md").read_text()


def test_table1_collect_tables_a_run_unpacked_under_its_own_row_name(tmp_path, capsys):
    """A `de+sc` run with another setting, unpacked as `de_sc_divrew/` beside `de_sc/`: its own row,
    labelled with its model, paired with the baseline, its setting named; and the report reads
    `de_sc/` as de+sc's directory, not whichever directory of a de+sc run sorts last."""
    from cdan_jax import runfiles

    out = tmp_path / "t1"
    fake_run(out / "baseline", [0, 1], algo="baseline")
    fake_run(out / "de_sc", [0, 1], algo="de+sc")
    fake_run(out / "de_sc_divrew", [0, 1], algo="de+sc", diversity_reward=0.3)
    (out / "notes").mkdir()  # no results.json: no row
    fake_run(out / "de+sc", [0, 1], algo="de+sc")  # named like the model, not its directory: no row
    rows = runfiles.table1_rows(out, table1.ALGOS)
    assert rows == {"baseline": out / "baseline", "de+sc": out / "de_sc", "de_sc_divrew": out / "de_sc_divrew"}
    assert runfiles.table1_rows(out, table1.ALGOS, needs="config.json") == rows
    assert table1.main(["--collect", "--out", str(out)]) == 0
    md = (out / "table1.md").read_text()
    labels = [r.split(" | ")[0] for r in md.splitlines() if "ours" in r and r.startswith("| ")]
    assert labels == ["| baseline (ours)", "| de+sc (ours)", "| de_sc_divrew (de+sc, ours)"]
    assert "| de_sc_divrew (paper)" not in md and "NSD[stage, maze] of de_sc_divrew" in md
    t = json.loads((out / "table1.json").read_text())
    assert list(t["models"]) == ["baseline", "de+sc", "de_sc_divrew"]
    assert t["models"]["de_sc_divrew"]["algo"] == "de+sc" and t["models"]["de+sc"]["algo"] == "de+sc"
    assert list(t["paired_vs_baseline"]) == ["de+sc", "de_sc_divrew"]
    assert list(t["paired_other_pairs"]) == ["de_sc_divrew - de+sc"]
    assert t["settings_differ"]["diversity_reward"] == {"baseline": 0.0, "de+sc": 0.0, "de_sc_divrew": 0.3}
    res = json.loads((out / "de_sc_divrew" / "results.json").read_text())
    assert t["models"]["de_sc_divrew"]["nsd_percent_per_seed"] == res["average_nsd_percent_per_seed"]
    # the rows' own numbers: de_sc_divrew 5 points above its model's, paired with it on both seeds
    res["average_nsd_percent_per_seed"] = [v + 5.0 for v in res["average_nsd_percent_per_seed"]]
    res["average_nsd_percent"] += 5.0
    (out / "de_sc_divrew" / "results.json").write_text(json.dumps(res))
    assert table1.main(["--collect", "--out", str(out)]) == 0
    t = json.loads((out / "table1.json").read_text())
    assert t["paired_other_pairs"]["de_sc_divrew - de+sc"]["difference_per_seed"] == pytest.approx([5.0, 5.0])
    assert t["models"]["de_sc_divrew"]["nsd_percent"] == pytest.approx(res["average_nsd_percent"])
    # a row whose name holds a '+' reads its own config.json, not that of the name with '_'
    fake_run(out / "de+sc_x", [0, 1], algo="de+sc", diversity_reward=0.7)
    fake_run(out / "de_sc_x", [0, 1], algo="de+sc", diversity_reward=0.2)
    assert table1.main(["--collect", "--out", str(out)]) == 0
    differ = json.loads((out / "table1.json").read_text())["settings_differ"]["diversity_reward"]
    assert differ["de+sc_x"] == 0.7 and differ["de_sc_x"] == 0.2
    import shutil

    for x in ("de+sc_x", "de_sc_x"):
        shutil.rmtree(out / x)
    # a row that cannot share the table (other mazes; a cut results.json) is left out and said, the
    # table still written; the misnamed de+sc/ is said too
    fake_run(out / "other_mazes", [0, 1], algo="de", stages=1)
    bad = json.loads((out / "other_mazes" / "results.json").read_text())
    bad["mazes"] = ["line", "maze2"]
    (out / "other_mazes" / "results.json").write_text(json.dumps(bad))
    fake_run(out / "cut", [0, 1], algo="sc")
    (out / "cut" / "results.json").write_text('{"mazes": [')
    capsys.readouterr()
    assert table1.main(["--collect", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "left out the row other_mazes: other_mazes was evaluated on ['line', 'maze2']" in said
    assert f"left out the row {out / 'cut' / 'results.json'} (" in said
    assert f"left out {out / 'de+sc'}: named like the model, not its directory (de_sc/)" in said
    assert list(json.loads((out / "table1.json").read_text())["models"]) == ["baseline", "de+sc", "de_sc_divrew"]
    for x in ("other_mazes", "cut"):
        shutil.rmtree(out / x)
    # the report: one row per directory, each from its own directory
    t1 = rundir.load_table1(out)
    assert t1.models["de_sc_divrew"]["algo"] == "de+sc"
    assert any("de+sc is named like the model" in n for n in t1.notes)
    assert list(t1.models) == ["baseline", "de+sc", "de_sc_divrew"]
    assert t1.models["de+sc"]["subdir"] == out / "de_sc" and t1.models["de_sc_divrew"]["subdir"] == out / "de_sc_divrew"
    (out / "table1.json").unlink()  # from the results.json files alone, the same rows
    t1 = rundir.load_table1(out)
    assert list(t1.models) == ["baseline", "de+sc", "de_sc_divrew"]
    assert t1.models["de_sc_divrew"]["nsd_percent"] == res["average_nsd_percent"]
    # a model's own directory still must hold that model's run
    shutil.rmtree(out / "baseline")
    fake_run(out / "baseline", [0, 1], algo="sc")
    assert table1.main(["--collect", "--out", str(out)]) == 2


def _gpu_call_files(src: Path, run: Path, algo: str, rc: str) -> None:
    """What one `gpu_table1.sh` call leaves in the device tool's files_at: t1_<algo>.tgz (t1/<algo>/...),
    its log and device.txt."""
    import tarfile

    f = algo.replace("+", "_")
    (run / "metrics.jsonl").write_text('{"iteration": 1}\n{"iteration": 2}\n')
    (run / "environment.jsonl").write_text('{"start": "fresh"}\n')
    src.mkdir(parents=True, exist_ok=True)
    with tarfile.open(src / f"t1_{f}.tgz", "w:gz") as tf:
        tf.add(run, arcname=f"t1/{f}")
    (src / f"t1_{f}.log").write_text(f"training...\n{rc}\n")
    (src / "device.txt").write_text("NVIDIA H100\n")


def test_unpack_table1_lays_a_gpu_call_out_refuses_to_overwrite_and_warns_on_a_partial_run(tmp_path):
    import lzma
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "probes" / "unpack_table1.sh"
    # the script's python3 is this interpreter (a venv's, through exec: a symlink would run its base
    # python), run from another directory, so cdan_jax comes in by the script's own path alone
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "python3").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (tmp_path / "bin" / "python3").chmod(0o755)
    env = {"PATH": f"{tmp_path / 'bin'}:/usr/bin:/bin"}
    run_in = dict(env=env, capture_output=True, text=True, cwd=tmp_path)
    run = fake_run(tmp_path / "run" / "de_sc", [0, 1], algo="de+sc")
    _gpu_call_files(tmp_path / "files", run, "de+sc", "rc=0 wall=12s")
    dest = tmp_path / "dest"
    out = subprocess.run(["bash", str(script), str(tmp_path / "files"), "de+sc", str(dest)], **run_in)
    assert out.returncode == 0, out.stderr
    assert f"{STAGES} of {STAGES} stages evaluated; log: rc=0 wall=12s" in out.stdout and "warning" not in out.stdout
    row = dest / "de_sc"
    assert sorted(p.name for p in row.iterdir()) == ["config.json", "environment.jsonl", "metrics.jsonl.xz",
                                                      "results.csv", "results.json", "results.md"]
    assert lzma.decompress((row / "metrics.jsonl.xz").read_bytes()).decode() == (run / "metrics.jsonl").read_text()
    assert (row / "results.json").read_text() == (run / "results.json").read_text()
    assert (dest / "run_de_sc.log").read_text().endswith("rc=0 wall=12s\n")
    assert (dest / "device_de_sc.txt").read_text() == "NVIDIA H100\n"
    # a second unpack into the same place is refused, and leaves what is there as it was
    again = subprocess.run(["bash", str(script), str(tmp_path / "files"), "de+sc", str(dest)], **run_in)
    assert again.returncode == 2 and "exists: move it first" in again.stderr
    assert (row / "results.json").read_text() == (run / "results.json").read_text()
    # every stage evaluated, then cut (the TT1 timeout in the last checkpoint save), or a log without
    # its rc line: results.json is whole, and the warning says so, not that the run was cut short
    for rc_line, shown, name in (("rc=124 wall=576", "rc=124 wall=576", "late"), ("", "no rc line", "norc")):
        _gpu_call_files(tmp_path / f"files_{name}", run, "de+sc", rc_line)
        late = subprocess.run(["bash", str(script), str(tmp_path / f"files_{name}"), "de+sc", str(dest),
                               f"de_sc_{name}"], **run_in)
        assert late.returncode == 0, late.stderr
        assert f"{STAGES} of {STAGES} stages evaluated; log: {shown}" in late.stdout
        assert "every stage was evaluated, but the run did not exit with rc 0" in late.stdout
        assert "did not finish its curriculum" not in late.stdout
    # another row name; a run cut after stage 1 of 2 (a results.json from before the "stages_done" key
    # counts its NSD matrix's rows, as table1 counts them) and a log whose rc is not 0: warned
    res = json.loads((run / "results.json").read_text())
    res.pop("stages_done", None)
    res["nsd_matrix"] = res["nsd_matrix"][:1]
    (run / "results.json").write_text(json.dumps(res))
    _gpu_call_files(tmp_path / "files2", run, "de+sc", "rc=124 wall=590s")
    cut = subprocess.run(["bash", str(script), str(tmp_path / "files2"), "de+sc", str(dest), "de_sc_cut"], **run_in)
    assert cut.returncode == 0, cut.stderr
    assert f"1 of {STAGES} stages evaluated; log: rc=124 wall=590s" in cut.stdout
    assert "warning: the run did not finish its curriculum" in cut.stdout and "results are whole" not in cut.stdout
    assert (dest / "de_sc_cut" / "results.json").is_file() and (dest / "run_de_sc_cut.log").is_file()
    # a tarball without results files (killed before its first evaluation): nothing is written
    (run / "results.json").unlink()
    _gpu_call_files(tmp_path / "files3", run, "de+sc", "rc=137")
    none = subprocess.run(["bash", str(script), str(tmp_path / "files3"), "de+sc", str(dest), "de_sc_none"], **run_in)
    assert none.returncode == 2 and "has no t1/de_sc/results.json" in none.stderr
    assert not (dest / "de_sc_none").exists() and not (dest / "run_de_sc_none.log").exists()
    # a check that fails (a python3 without cdan_jax, say) comes before anything is written
    (tmp_path / "nopy").mkdir()
    (tmp_path / "nopy" / "python3").write_text("#!/bin/sh\necho 'No module named numpy' >&2; exit 1\n")
    (tmp_path / "nopy" / "python3").chmod(0o755)
    failed = subprocess.run(["bash", str(script), str(tmp_path / "files"), "de+sc", str(dest), "de_sc_nopy"],
                            **dict(run_in, env={"PATH": f"{tmp_path / 'nopy'}:/usr/bin:/bin"}))
    assert failed.returncode != 0 and "No module named numpy" in failed.stderr
    assert not [p.name for p in dest.iterdir() if "nopy" in p.name]
