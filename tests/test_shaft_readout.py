"""The curriculum probe's read-out (benchmarks/probes/shaft_readout.py) on hand-made run directories."""

import json
import math

import numpy as np
import pytest

from benchmarks.probes.shaft_readout import (compare, main, read_row, select_seeds, stage_progress, stage_spread,
                                            summarize, variance_ratio)

MAZES = ["line", "maze1", "maze2"]


def _run_dir(path, seeds, nsd, progress):
    """nsd: [S, stages, mazes] in fractions; progress: {(stage, maze): [per-iteration values]}."""
    path.mkdir()
    (path / "results.json").write_text(json.dumps({"mazes": MAZES, "seeds": seeds, "nsd_matrix_per_seed": nsd}))
    rows = []
    for stage in (1, 2, 3):
        n = max(len(v) for (s, _), v in progress.items() if s == stage)
        for it in range(n):
            r = {"stage": stage, "iteration": it + 1}
            for m in MAZES:
                vals = progress.get((stage, m))
                r[f"maze/{m}/progress_per_step"] = vals[it] if vals else float("nan")
            rows.append(r)
    # NaN is written as the bare token, as json.dumps does for the trainer's metrics.jsonl
    (path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n{\"stage\": 3, \"itera")
    return path


def _nsd(offset):
    # after stage s (rows) x maze (cols); one seed
    return [[[0.1 + offset, 0.0, 0.0], [0.2 + offset, 0.3, 0.05 + offset], [0.3, 0.4, 0.5 + offset]]]


@pytest.fixture
def rows(tmp_path):
    prog = {(1, "line"): [0.0, 0.1, 0.2, 0.3], (2, "maze1"): [math.nan, 0.4, 0.6, 0.8], (2, "line"): [1, 1, 1, 1],
            (3, "maze2"): [0.1, 0.3, 0.5, 0.7]}
    a = _run_dir(tmp_path / "a", [100], _nsd(0.0), prog)
    b = _run_dir(tmp_path / "b", [101], _nsd(0.1), prog)
    c = _run_dir(tmp_path / "c", [100, 101], [_nsd(0.02)[0], _nsd(0.14)[0]], prog)
    return {"ref": read_row([a, b], k=2), "new": read_row([c], k=2)}


def test_stage_progress_skips_nan_and_reads_only_the_maze_own_stage(tmp_path):
    d = _run_dir(tmp_path / "a", [0], _nsd(0.0), {(1, "line"): [0.0, 0.1, 0.2, 0.3], (2, "maze1"): [math.nan, 0.4, 0.6, 0.8],
                                                  (2, "line"): [9, 9, 9, 9], (3, "maze2"): [0.1, 0.3, 0.5, 0.7]})
    rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()[:-1]]
    start, end = stage_progress(rows, MAZES, k=2)
    assert start == pytest.approx({"line": 0.05, "maze1": 0.5, "maze2": 0.2})
    assert end == pytest.approx({"line": 0.25, "maze1": 0.7, "maze2": 0.6})


def test_read_row_concatenates_seeds_and_reads_zero_shot_and_diagonal(rows):
    ref = rows["ref"]
    assert ref["seeds"] == [100, 101]
    # zero-shot: maze1 after stage 1 (0.0), maze2 after stage 2 (0.05 + offset), in %
    assert ref["zero_shot"]["maze1"] == pytest.approx([0.0, 0.0])
    assert ref["zero_shot"]["maze2"] == pytest.approx([5.0, 15.0])
    assert ref["own_stage"]["line"] == pytest.approx([10.0, 20.0])
    assert ref["own_stage"]["maze2"] == pytest.approx([50.0, 60.0])
    assert ref["final_average"] == pytest.approx([100 * 1.2 / 3, 100 * 1.3 / 3], rel=1e-6)  # full precision (float32 sums)
    assert len(ref["stage_start_progress"]) == 2


def test_the_statistics_use_full_precision_and_only_the_output_is_rounded(tmp_path):
    """Run directories whose final maze2 NSD differs by 0.0004 and 0.0016 points: rounded to 3
    places first they would give 0.0 and 0.002 (half-width 12.7062 * 0.00141); from the values,
    mean 0.001 and half-width 12.7062 * 0.0006 / 1."""
    from benchmarks.probes.shaft_readout import format_readout, rounded

    prog = {(1, "line"): [0.0], (2, "maze1"): [0.0], (3, "maze2"): [0.0]}

    def nsd(last):  # [1 seed, 3 stages, 3 mazes] in fractions
        return [[[0.1, 0.0, 0.0], [0.2, 0.3, 0.05], [0.3, 0.4, last]]]

    ref = [_run_dir(tmp_path / f"r{s}", [s], nsd(0.5), prog) for s in (0, 1)]
    new = [_run_dir(tmp_path / "n0", [0], nsd(0.500004), prog), _run_dir(tmp_path / "n1", [1], nsd(0.500016), prog)]
    rows = {"ref": read_row(ref, k=1), "new": read_row(new, k=1)}
    d = compare(rows)["new - ref"]["final/maze2"]
    assert d["mean"] == pytest.approx(0.001, abs=1e-6)
    assert d["ci95"] == pytest.approx(12.706205 * 0.0006, rel=1e-3)
    assert d["per_seed"] == pytest.approx([0.0, 0.002], abs=1e-9)  # the printed per-seed values are rounded
    assert rounded({"a": [1.23456, 2], "b": 0.25}) == {"a": [1.235, 2], "b": 0.25}
    assert "after stage 3: line 30.0,30.0; maze1 40.0,40.0; maze2 50.0,50.0" in format_readout(rows, {})


def test_compare_pairs_by_seed(rows):
    d = compare(rows)["new - ref"]
    # final maze2: seed 100 0.52 - 0.50, seed 101 0.64 - 0.60, in %
    assert d["final/maze2"]["per_seed"] == pytest.approx([2.0, 4.0])
    assert d["final/maze2"]["mean"] == pytest.approx(3.0)
    # t(0.975, 1) * std([2, 4], ddof=1) / sqrt(2) = 12.706 * 1.4142 / 1.4142
    assert d["final/maze2"]["ci95"] == pytest.approx(12.7062, rel=1e-4)
    # paired t = mean / (std / sqrt(2)) = 3 / 1 on 1 degree of freedom (Cauchy): p = 1 - 2 atan(3) / pi
    assert d["final/maze2"]["p"] == pytest.approx(1 - 2 * math.atan(3.0) / math.pi, rel=1e-6)
    assert math.isnan(d["final/line"]["p"])  # no spread: no test
    assert d["zero_shot/maze2"]["per_seed"] == pytest.approx([2.0, 4.0])
    assert d["final/line"]["per_seed"] == pytest.approx([0.0, 0.0])
    # line after stage 1: seed 100 0.12 - 0.10, seed 101 0.24 - 0.20, in %
    assert d["own_stage/line"]["per_seed"] == pytest.approx([2.0, 4.0])
    assert d["own_stage/maze2"]["per_seed"] == pytest.approx([2.0, 4.0])


def test_all_pairs_pairs_every_row_with_every_earlier_one(rows, tmp_path):
    prog = {(1, "line"): [0.0, 0.1], (2, "maze1"): [0.4, 0.6], (3, "maze2"): [0.1, 0.3]}
    third = read_row([_run_dir(tmp_path / "d", [100, 101], [_nsd(0.05)[0], _nsd(0.2)[0]], prog)], k=2)
    three = {**rows, "third": third}
    assert list(compare(three)) == ["new - ref", "third - ref"]
    every = compare(three, all_pairs=True)
    assert list(every) == ["new - ref", "third - ref", "third - new"]
    assert json.dumps(every["new - ref"]) == json.dumps(compare(rows)["new - ref"])  # NaN p: compare as text
    # final maze2 (0.5 + offset): third - new = (0.05 - 0.02, 0.2 - 0.14) in %
    assert every["third - new"]["final/maze2"]["per_seed"] == pytest.approx([3.0, 6.0])


def test_forgetting_per_seed_is_table1s_and_is_paired(rows):
    # line: best of stages 1-2 (0.2 + o) minus final 0.3; maze1: 0.3 minus 0.4; maze2 (last): none.
    # Mean over the two, in %: 100 * (o / 2 - 0.1)
    assert rows["ref"]["final_forgetting"] == pytest.approx([-10.0, -5.0])  # offsets 0.0, 0.1
    assert rows["new"]["final_forgetting"] == pytest.approx([-9.0, -3.0])  # offsets 0.02, 0.14
    assert compare(rows)["new - ref"]["final_forgetting"]["per_seed"] == pytest.approx([1.0, 2.0])


def test_select_seeds_cuts_every_per_seed_read_out_and_the_pairing_follows(rows, tmp_path, capsys):
    one = {name: select_seeds(r, [101]) for name, r in rows.items()}
    assert one["new"]["seeds"] == [101] and one["ref"]["seeds"] == [101]
    # seed 101 of "new" has offset 0.14: final maze2 0.64, in %
    assert one["new"]["nsd_per_seed"] == [rows["new"]["nsd_per_seed"][1]]
    assert one["new"]["final_average"] == [rows["new"]["final_average"][1]]
    assert one["new"]["final_forgetting"] == pytest.approx([-3.0])
    assert one["new"]["zero_shot"]["maze2"] == pytest.approx([100 * (0.05 + 0.14)])
    assert one["new"]["own_stage"]["line"] == pytest.approx([100 * (0.1 + 0.14)])
    # "new" is one directory with both seeds: its progress stays; "ref" drops directory a (seed 100 only)
    assert one["new"]["stage_start_progress"] == rows["new"]["stage_start_progress"]
    assert one["ref"]["run_dirs"] == [rows["ref"]["run_dirs"][1]] and one["ref"]["dir_seeds"] == [[101]]
    assert one["ref"]["stage_start_progress"] == [rows["ref"]["stage_start_progress"][1]]
    d = compare(one)["new - ref"]
    assert d["final/maze2"]["seeds"] == [101]
    assert d["final/maze2"]["per_seed"] == pytest.approx([4.0]) and math.isnan(d["final/maze2"]["ci95"])
    assert d["final_forgetting"]["per_seed"] == pytest.approx([2.0])
    # the order asked for is the order kept
    assert select_seeds(rows["new"], [101, 100])["final_average"] == rows["new"]["final_average"][::-1]
    with pytest.raises(ValueError, match=r"no seed\(s\) \[102\]"):
        select_seeds(rows["new"], [100, 102])
    # a seed twice would count its pair twice; none at all is no read-out
    with pytest.raises(ValueError, match="repeat"):
        select_seeds(rows["new"], [100, 100, 101])
    with pytest.raises(ValueError, match="no seed given"):
        select_seeds(rows["new"], [])
    # through the CLI, into the JSON read-out
    c = tmp_path / "c"
    main([f"new={c}", f"also={c}", "--seeds", "100", "--out", str(tmp_path / "r.json")])
    out = json.loads((tmp_path / "r.json").read_text())
    assert out["seeds"] == [100] and out["rows"]["new"]["seeds"] == [100]
    assert out["differences"]["also - new"]["final_average"]["per_seed"] == [0.0]
    for bad in ("", "0,1,", "0,x", "100,100"):
        with pytest.raises(SystemExit):
            main([f"new={c}", "--seeds", bad])
    assert main([f"new={c}", "--seeds", "7"]) == 2  # a seed no row has: an error line, not a traceback
    assert "no seed(s) [7]" in capsys.readouterr().err
    assert main([str(c)]) == 2 and "a row is NAME=RUN_DIR" in capsys.readouterr().err
    # one seed: the difference, and no interval or test (not "± nan, p nan")
    assert main([f"new={c}", f"also={c}", "--seeds", "101"]) is None
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("  final_average:"))
    assert line == "  final_average: +0.00 (1 seed: no interval, no test) (per seed [0.0])"


def test_a_per_seed_read_out_of_another_length_fails_the_pairing(rows):
    broken = dict(rows["new"], final_average=rows["new"]["final_average"][:1])
    with pytest.raises(ValueError):
        compare({"ref": rows["ref"], "new": broken})


def test_repeated_seeds_are_refused(tmp_path):
    a = _run_dir(tmp_path / "a", [100], _nsd(0.0), {(1, "line"): [0.1], (2, "maze1"): [0.1], (3, "maze2"): [0.1]})
    with pytest.raises(ValueError, match="seeds repeat"):
        read_row([a, a], k=1)


def test_zero_shot_of_a_row_cut_after_two_stages(tmp_path):
    nsd = np.asarray(_nsd(0.0))[:, :2].tolist()  # the run was killed during stage 3
    a = _run_dir(tmp_path / "a", [100], nsd, {(1, "line"): [0.1], (2, "maze1"): [0.1], (3, "maze2"): [0.1]})
    r = read_row([a], k=1)
    assert set(r["zero_shot"]) == {"maze1", "maze2"}
    assert set(r["own_stage"]) == {"line", "maze1"}


def test_rows_over_different_stage_counts_are_refused_unless_cut_to_the_same(rows, tmp_path):
    """A row killed in stage 3 against rows that finished: `compare` refuses, and `stages=2` reads
    every row's stage 2 as its final one."""
    prog = {(1, "line"): [0.1], (2, "maze1"): [0.2], (3, "maze2"): [0.3]}
    cut = _run_dir(tmp_path / "cut", [100, 101], [np.asarray(_nsd(0.0))[0, :2].tolist(),
                                                   np.asarray(_nsd(0.1))[0, :2].tolist()], prog)
    with pytest.raises(ValueError, match="different numbers of stages"):
        compare({"cut": read_row([cut], k=1), **rows})
    two = {"cut": read_row([cut], k=1, stages=2), "new": read_row([tmp_path / "c"], k=1, stages=2)}
    d = compare(two)["new - cut"]
    # after stage 2 (0.2 + o, 0.3, 0.05 + o): new's offsets 0.02, 0.14 against cut's 0.0, 0.1, in %
    assert d["final_average"]["per_seed"] == pytest.approx([100 * 0.04 / 3, 100 * 0.08 / 3], abs=1e-3)
    assert d["final/maze2"]["per_seed"] == pytest.approx([2.0, 4.0])
    assert "own_stage/maze2" not in d
    assert math.isnan(two["new"]["stage_end_progress"][0]["maze2"])  # stage 3 is not read
    assert two["new"]["stage_end_progress"][0]["maze1"] == pytest.approx(0.8)  # the fixture's last stage-2 value
    with pytest.raises(ValueError, match="fewer than --stages 3"):
        read_row([cut], k=1, stages=3)
    with pytest.raises(ValueError, match="at least 1, got 0"):
        read_row([cut], k=1, stages=0)


def test_a_run_without_results_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no results.json"):
        read_row([tmp_path / "empty"], k=1)


def test_metric_contrast_pairs_units_and_pools_joined_dirs(tmp_path):
    """benchmarks/probes/metric_contrast.py: stage means per unit, a unit of two dirs is their mean,
    A - B paired by position with the t half-width; a metric a unit never logged is skipped."""
    from benchmarks.probes.metric_contrast import contrast

    def run(name, per_stage):  # per_stage: {stage: [values of "x" per iteration]}
        d = tmp_path / name
        d.mkdir()
        rows = [{"stage": s, "x": v, "y": float("nan")} for s, vals in per_stage.items() for v in vals]
        (d / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
        return d

    a = [[run("a0", {1: [1.0, 3.0]})], [run("a1", {1: [5.0]})], [run("a2", {1: [4.0, 4.0, 7.0]})]]
    b = [[run("b0", {1: [0.0]})], [run("b1", {1: [2.0]}), run("b2", {1: [4.0, 6.0]})], [run("b3", {1: [3.0]})]]
    out = contrast(a, b, [1], ["x", "y"])[1]
    assert "y" not in out  # only NaN logged
    # unit means: A 2, 5, 5; B 0, (2 + 5) / 2 = 3.5, 3 -> differences 2, 1.5, 2
    np.testing.assert_allclose(out["x"]["per_pair"], [2.0, 1.5, 2.0])
    assert out["x"]["diff"] == pytest.approx(5.5 / 3)
    d = np.array([2.0, 1.5, 2.0])
    assert out["x"]["half_width"] == pytest.approx(4.302652729911275 * d.std(ddof=1) / math.sqrt(3))
    # the last third of each stage: A 3, 5, 7; B 0, (2 + 6) / 2 = 4, 3
    np.testing.assert_allclose(contrast(a, b, [1], ["x"], tail=1 / 3)[1]["x"]["per_pair"], [3.0, 1.0, 4.0])
    with pytest.raises(ValueError, match="pair by position"):
        contrast(a, b[:2], [1], ["x"])


def test_goal_cell_rate_per_seed_from_either_results_layout(tmp_path):
    """The success read-out: one-seed directories from their per-maze `final` rates, a vmapped one
    from `success_matrix_per_seed`; paired by seed like NSD. Hand values: ref seed 100 (0.5, 0, 1)
    -> 50%, seed 101 (1, 1, 0.1) -> 70%; new after stage 3 (0.6, 0.3, 0.9) -> 60% and (1, 1, 0.4)
    -> 80%: +10 and +10."""
    prog = {(1, "line"): [0.1], (2, "maze1"): [0.2], (3, "maze2"): [0.3]}

    def one_seed(name, seed, rates):
        d = _run_dir(tmp_path / name, [seed], _nsd(0.0), prog)
        res = json.loads((d / "results.json").read_text())
        res["final"] = {m: {"success_rate": r} for m, r in zip(MAZES, rates)}
        (d / "results.json").write_text(json.dumps(res))
        return d

    a, b = one_seed("a", 100, [0.5, 0.0, 1.0]), one_seed("b", 101, [1.0, 1.0, 0.1])
    c = _run_dir(tmp_path / "c", [101, 100], [_nsd(0.0)[0]] * 2, prog)
    res = json.loads((c / "results.json").read_text())
    zeros = [[0.0] * 3] * 2
    res["success_matrix_per_seed"] = [zeros + [[1.0, 1.0, 0.4]], zeros + [[0.6, 0.3, 0.9]]]  # seeds 101, 100
    (c / "results.json").write_text(json.dumps(res))
    rows = {"ref": read_row([a, b], k=1), "new": read_row([c], k=1)}
    assert rows["ref"]["final_success_average"] == pytest.approx([50.0, 70.0])
    assert rows["new"]["final_success_average"] == pytest.approx([80.0, 60.0])
    d = compare(rows)["new - ref"]["final_success_average"]
    assert d["seeds"] == [101, 100] and d["per_seed"] == pytest.approx([10.0, 10.0])
    # cut to one seed with the others: seed 100's rate, 60 against 50
    only = {name: select_seeds(r, [100]) for name, r in rows.items()}
    assert only["new"]["final_success_average"] == pytest.approx([60.0])
    assert compare(only)["new - ref"]["final_success_average"]["per_seed"] == pytest.approx([10.0])
    # read over fewer stages than it evaluated, a one-seed run's `final` rates are not those stages'
    assert read_row([a], k=1, stages=2)["final_success_average"] is None
    assert read_row([c], k=1, stages=2)["final_success_average"] == pytest.approx([0.0, 0.0])
    # a row without the rates is not compared
    no_rates = {"ref": read_row([_run_dir(tmp_path / "e", [100], _nsd(0.0), prog)], k=1), "new": rows["new"]}
    assert no_rates["ref"]["final_success_average"] is None
    assert "final_success_average" not in compare(no_rates)["new - ref"]



def test_summary_gives_each_rows_mean_interval_sd_and_the_variance_ratio_against_the_first():
    # ref [0, 2, 4]: mean 2, SD 2; new [1, 2, 3]: SD 1. Ratio 4 on (2, 2) df, where P(F >= x) = 1 / (1 + x)
    rows = {"ref": {"final_average": [0.0, 2.0, 4.0], "final_success_average": None, "final_forgetting": [1.0, 1.0, 4.0]},
            "new": {"final_average": [1.0, 2.0, 3.0], "final_success_average": [5.0, 6.0, 7.0], "final_forgetting": None}}
    s = summarize(rows)
    assert set(s["ref"]) == {"final_average", "final_forgetting"} and set(s["new"]) == {"final_average", "final_success_average"}
    fa = s["ref"]["final_average"]
    assert (fa["n"], fa["mean"], fa["sd"]) == (3, 2.0, 2.0)
    assert fa["ci95"] == pytest.approx(4.302653 * 2 / math.sqrt(3), rel=1e-6)  # t(0.975, 2) = 4.302653
    assert "variance_ratio_vs_first" not in fa  # the first row is the reference
    vr = s["new"]["final_average"]["variance_ratio_vs_first"]
    assert vr["ratio"] == pytest.approx(4.0) and vr["df"] == [2, 2] and vr["p_one_sided"] == pytest.approx(0.2)
    assert "variance_ratio_vs_first" not in s["new"]["final_success_average"]  # the first row has none
    # unpaired: rows of other lengths are fine; ref [0, 2, 4] against [1, 3] (var 2): ratio 2 on (2, 1) df,
    # P(F(2, 1) >= 2) = 1 / sqrt(1 + 2 * 2) (F(2, m)'s survival is (1 + 2x/m)^(-m/2)); swapped df would give 0.293
    vr = variance_ratio([0.0, 2.0, 4.0], [1.0, 3.0])
    assert vr["ratio"] == pytest.approx(2.0) and vr["df"] == [2, 1]
    assert vr["p_one_sided"] == pytest.approx(1 / math.sqrt(5))
    # Brown-Forsythe: the one-way ANOVA of the absolute deviations from each row's median, [2, 0, 2] and [1, 1]:
    # group means 4/3 and 1, grand mean 1.2; SSB = 3 (4/3 - 1.2)^2 + 2 (0.2)^2 = 2/15, SSW = 8/3; F = (2/15) / (8/9) = 0.15
    from scipy import stats
    assert vr["brown_forsythe_p"] == pytest.approx(float(stats.f.sf(0.15, 1, 3)))
    # no spread in the row, or one value: no test
    assert math.isnan(variance_ratio([0.0, 2.0], [1.0, 1.0])["p_one_sided"])
    assert math.isnan(variance_ratio([0.0, 2.0], [1.0])["ratio"])


def test_the_summary_reaches_the_printed_and_json_read_out(rows, tmp_path, capsys):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    main([f"ref={a},{b}", f"new={c}", "--out", str(tmp_path / "r.json")])
    out = json.loads((tmp_path / "r.json").read_text())
    for name in ("ref", "new"):
        fa = out["summary"][name]["final_average"]
        assert fa["mean"] == pytest.approx(float(np.mean(rows[name]["final_average"])))
        assert fa["sd"] == pytest.approx(float(np.std(rows[name]["final_average"], ddof=1)))
    vr = out["summary"]["new"]["final_average"]["variance_ratio_vs_first"]
    assert vr["ratio"] == pytest.approx(np.var(rows["ref"]["final_average"], ddof=1) / np.var(rows["new"]["final_average"], ddof=1))
    text = capsys.readouterr().out
    assert "-- new, over its own seeds (mean ± 95% t, SD):" in text
    assert "variance ref / new" in text and "one-sided F p" in text


def test_stage_spread_gives_the_sd_after_each_stage_and_the_last_stages_catch_up():
    # three seeds, two stages, two mazes; maze averages after stage 1: 10, 20, 30; after stage 2: 40, 40, 46
    nsd = [[[10, 10], [40, 40]], [[20, 20], [30, 50]], [[25, 35], [46, 46]]]
    sp = stage_spread(nsd)
    assert sp["sd_after_stage"] == pytest.approx([10.0, math.sqrt(12.0)])  # [40, 40, 46]: mean 42, SS 24, / 2
    # gains 30, 20, 16 against 10, 20, 30: x - 20 = -10, 0, 10; gain - 22 = 8, -2, -6; r = -140 / sqrt(200 * 104)
    assert sp["last_gain_corr"] == pytest.approx(-140 / math.sqrt(200 * 104))
    assert math.isnan(stage_spread(nsd[:2])["last_gain_corr"])  # two seeds: no correlation
    assert math.isnan(stage_spread([[[1, 1]], [[2, 2]], [[3, 3]]])["last_gain_corr"])  # one stage
    assert stage_spread(nsd[:1])["sd_after_stage"][0] != stage_spread(nsd[:1])["sd_after_stage"][0]  # NaN, one seed
