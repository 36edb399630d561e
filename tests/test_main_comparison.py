"""Issue 10's pooled comparison (benchmarks/probes/main_comparison.py) on hand-made run directories."""

import json

import numpy as np
import pytest

from benchmarks.probes import main_comparison as mc

MAZES = ["line", "corner1"]


def _run(root, rel, seeds, finals, success=None, algo=None, stages=2, preset="gpu"):
    """A run directory as the trainer writes its results.json and config.json, for the keys the
    comparison reads: the final average % NSD per seed is ``100 * finals[s]``; ``success`` [S]
    per-seed goal-cell fractions, if given; the algo from the path unless given."""
    d = root / rel
    d.mkdir(parents=True)
    algo = algo or {"de_sc": "de+sc"}.get(d.name, d.name)
    res = {"algo": algo, "mazes": MAZES, "seeds": list(seeds), "stages_done": stages,
           "nsd_matrix": [[0.0, 0.0]] * stages, "nsd_matrix_per_seed": [[[0.0, 0.0]] * stages for _ in seeds],
           "average_nsd_percent_per_seed": [100 * f for f in finals]}
    if success is not None:
        res["success_matrix_per_seed"] = [[[0.0, 0.0], [x, x]] for x in success]
    (d / "results.json").write_text(json.dumps(res))
    (d / "config.json").write_text(json.dumps({"algo": algo, "preset": preset}))
    return rel


@pytest.fixture
def sets(tmp_path):
    a = mc.SeedSet("A", (0, 1), "H200", {
        "baseline": _run(tmp_path, "a/baseline", (0, 1), [0.5, 0.6]),
        "de": _run(tmp_path, "a/de", (0, 1), [0.52, 0.55]),
        "sc": _run(tmp_path, "a/sc", (0, 1), [0.5, 0.61])})
    b = mc.SeedSet("B", (5, 6), "H100", {
        "baseline": _run(tmp_path, "b/baseline", (5, 6), [0.7, 0.8], success=[0.2, 0.4]),
        "sc": _run(tmp_path, "b/sc", (5, 6), [0.73, 0.79], success=[0.5, 0.4])})
    return tmp_path, (a, b)


def test_pools_each_model_over_the_sets_that_have_it_with_hand_derived_differences(sets, tmp_path):
    root, seed_sets = sets
    out = mc.main(["--out", str(tmp_path / "mc")], sets=seed_sets, root=root)
    sc = out["models"]["sc"]
    assert list(sc["sets"]) == ["A", "B"]
    d = sc["pooled"]["final_average"]
    # per seed (% NSD): 0, +1, +3, -1 (seeds 0, 1, 5, 6); mean 0.75, sd sqrt(2.9167); t(0.975, 3) = 3.182446
    assert d["seeds"] == [0, 1, 5, 6]
    assert d["per_seed"] == pytest.approx([0.0, 1.0, 3.0, -1.0], abs=1e-9)
    assert d["mean"] == pytest.approx(0.75)
    assert d["ci95"] == pytest.approx(3.182446 * np.sqrt(35 / 12) / 2, rel=1e-5)
    assert sc["sets"]["B"]["final_average"]["per_seed"] == pytest.approx([3.0, -1.0], abs=1e-9)
    # the goal-cell rate: only set B keeps it per seed, so it alone is pooled
    s = sc["pooled"]["final_success_average"]
    assert s["sets"] == ["B"] and s["per_seed"] == pytest.approx([30.0, 0.0], abs=1e-9)
    assert sc["sets"]["A"]["final_success_average"] is None
    # de is in set A only; de+sc in none
    assert list(out["models"]["de"]["sets"]) == ["A"]
    assert out["models"]["de"]["pooled"]["final_average"]["per_seed"] == pytest.approx([2.0, -5.0], abs=1e-9)
    assert out["models"]["de+sc"] == {"sets": {}, "pooled": {}}
    md = (tmp_path / "mc.md").read_text()
    assert "| **`sc`** | **pooled, 4 seeds** |  | below the baseline on 1 of 4 | **+0.75 ± 2.72** (-1.97 to +3.47) |" in md
    assert "| `sc` | B | 2 | +30.0, +0.0 | +15.00 ± 190.59 | 0.50 |" in md
    assert json.loads((tmp_path / "mc.json").read_text()) == json.loads(json.dumps(out))


def test_a_one_seed_set_has_no_interval_and_writes_strict_json(tmp_path):
    one = mc.SeedSet("one", (3,), "H100", {"baseline": _run(tmp_path, "o/baseline", (3,), [0.5]),
                                          "sc": _run(tmp_path, "o/sc", (3,), [0.52])})
    out = mc.main(["--out", str(tmp_path / "mc")], sets=(one,), root=tmp_path)
    d = out["models"]["sc"]["pooled"]["final_average"]
    assert d["per_seed"] == pytest.approx([2.0]) and d["ci95"] is None and d["p"] is None
    json.loads((tmp_path / "mc.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    md = (tmp_path / "mc.md").read_text()
    assert "| **`sc`** | **pooled, 1 seeds** |  | below the baseline on 0 of 1 | **+2.00** | - |" in md
    assert "| `de` | no seed set |" in md


@pytest.mark.parametrize("case, match", [
    ("seeds", r"seed set 'B', baseline: .*b/baseline: seeds \[5, 6\], but the set names \[5, 7\]"),
    ("shared seed", r"seed 0 is in both 'A' and 'B'"),
    ("same name", r"seed set names repeat: \['A', 'A'\]"),
    ("unknown run", r"seed set 'B': runs named \['de_sc'\]"),
    ("no baseline", r"seed set 'B' has \['sc'\] but no baseline"),
    ("device of no run", r"seed set 'B': run_devices names \['de'\], which it has no run of"),
    ("empty device", r"seed set 'B': run_devices \{'sc': ''\} is empty or the set's own device 'H100'"),
    ("own device", r"seed set 'B': run_devices \{'sc': 'H100'\} is empty or the set's own device 'H100'"),
])
def test_a_list_that_would_pool_wrongly_is_refused(sets, tmp_path, case, match):
    root, (a, b) = sets
    wrong = {"seeds": mc.SeedSet("B", (5, 7), "H100", b.runs),
             "shared seed": mc.SeedSet("B", (0, 6), "H100", b.runs),
             "same name": mc.SeedSet("A", (5, 6), "H100", b.runs),
             "unknown run": mc.SeedSet("B", (5, 6), "H100", {**b.runs, "de_sc": "b/sc"}),
             "no baseline": mc.SeedSet("B", (5, 6), "H100", {"sc": b.runs["sc"]}),
             "device of no run": mc.SeedSet("B", (5, 6), "H100", b.runs, run_devices={"de": "H200"}),
             "empty device": mc.SeedSet("B", (5, 6), "H100", b.runs, run_devices={"sc": ""}),
             "own device": mc.SeedSet("B", (5, 6), "H100", b.runs, run_devices={"sc": "H100"})}[case]
    with pytest.raises(ValueError, match=match):
        mc.main(["--out", str(tmp_path / "mc")], sets=(a, wrong), root=root)


@pytest.mark.parametrize("case, match", [
    ("cut short", r"b/sc2: 1 of 2 stages evaluated; only whole curricula are pooled"),
    ("other algo", r"b/sc2: holds a de run"),
    ("other preset", r"b/sc2: trained with the 'smoke' preset, not 'gpu'"),
    ("missing", r"seed set 'B', sc: .*b/nowhere: no results.json"),
    ("other device", r"b/sc2: ran on \['NVIDIA H100 80GB HBM3', 'NVIDIA H200'\], but the set names H100"),
])
def test_a_run_that_is_not_a_whole_gpu_curriculum_of_its_model_is_refused(sets, tmp_path, case, match):
    root, (a, b) = sets
    kw = {"cut short": {"stages": 1}, "other algo": {"algo": "de"}, "other preset": {"preset": "smoke"},
          "other device": {}}.get(case)
    rel = "b/nowhere" if kw is None else _run(root, "b/sc2", (5, 6), [0.7, 0.8], algo=kw.get("algo", "sc"),
                                                  **{k: v for k, v in kw.items() if k != "algo"})
    if case == "other device":  # two starts, one of them elsewhere
        (root / rel / "environment.jsonl").write_text(
            json.dumps({"device": "NVIDIA H100 80GB HBM3"}) + "\n" + json.dumps({"device": "NVIDIA H200"}) + "\n")
    wrong = mc.SeedSet("B", (5, 6), "H100", {**b.runs, "sc": rel})
    with pytest.raises(ValueError, match=match):
        mc.main(["--out", str(tmp_path / "mc")], sets=(a, wrong), root=root)


def test_the_committed_table_is_the_scripts_output(tmp_path):
    """The committed main_comparison.{md,json} are what the script writes from the committed runs."""
    out = tmp_path / "mc"
    mc.main(["--out", str(out)])
    for ext in (".md", ".json"):
        assert out.with_suffix(ext).read_text() == (mc.RESULTS / "cdan_probes" / f"main_comparison{ext}").read_text()


def test_a_pair_split_across_cards_is_named_and_pooled_also_without(sets, tmp_path):
    """A run that came on another card than its set's (run_devices): its environment.jsonl is checked
    against that card, the device column names both, and a second pooled row leaves its pairs out."""
    root, (a, b) = sets
    (root / b.runs["sc"] / "environment.jsonl").write_text(json.dumps({"device": "NVIDIA H200"}) + "\n")
    with pytest.raises(ValueError, match=r"b/sc: ran on \['NVIDIA H200'\], but the set names H100"):
        mc.main(["--out", str(tmp_path / "mc")], sets=(a, b), root=root)
    split = mc.SeedSet("B", (5, 6), "H100", b.runs, run_devices={"sc": "H200"})
    out = mc.main(["--out", str(tmp_path / "mc")], sets=(a, split), root=root)
    sc = out["models"]["sc"]
    assert sc["sets"]["B"]["device"] == "baseline H100, sc H200" and sc["sets"]["A"]["device"] == "H200"
    assert sc["pooled"]["final_average"]["seeds"] == [0, 1, 5, 6]
    one = sc["pooled_one_card"]["final_average"]  # set A alone: 0, +1
    assert one["sets"] == ["A"] and one["per_seed"] == pytest.approx([0.0, 1.0], abs=1e-9)
    assert one["mean"] == pytest.approx(0.5) and one["ci95"] == pytest.approx(12.706205 * np.sqrt(0.5) / np.sqrt(2), rel=1e-5)
    assert "pooled_one_card" not in out["models"]["de"]  # de's one pair shares a card
    md = (tmp_path / "mc.md").read_text()
    assert "| `sc` | B | baseline H100, sc H200 | +3.00, -1.00 |" in md
    assert "| `sc` | pooled, the 2 seeds whose pair ran on one card |  | below the baseline on 0 of 2 | +0.50 ± 6.35" in md


def test_the_split_is_read_from_both_sides_of_a_pair(sets, tmp_path):
    """An override of the baseline's card splits every model's pair in the set; overriding both runs of a
    pair to one card does not; a list whose every pair is split says so instead of a silent absence."""
    root, (a, b) = sets
    env = {"NVIDIA H200": ["b/baseline"], "NVIDIA H100 80GB HBM3": ["b/sc"]}
    for card, dirs in env.items():
        for rel in dirs:
            (root / rel / "environment.jsonl").write_text(json.dumps({"device": card}) + "\n")
    base = mc.SeedSet("B", (5, 6), "H100", b.runs, run_devices={"baseline": "H200"})
    out = mc.main(["--out", str(tmp_path / "mc")], sets=(a, base), root=root)["models"]["sc"]
    assert out["sets"]["B"]["device"] == "baseline H200, sc H100"
    assert out["pooled_one_card"]["final_average"]["sets"] == ["A"]
    # the goal-cell rate is kept in set B only, so no pair on one card keeps it: no second row for it
    md = (tmp_path / "mc.md").read_text()
    assert md.count("| `sc` | B | 2 |") == 1 and "(the pairs on one card)" not in md

    same = mc.SeedSet("B", (5, 6), "H100", {"baseline": b.runs["baseline"], "sc": b.runs["sc"]},
                      run_devices={"baseline": "H200", "sc": "H200"})
    (root / "b/sc/environment.jsonl").write_text(json.dumps({"device": "NVIDIA H200"}) + "\n")
    out = mc.main(["--out", str(tmp_path / "mc")], sets=(a, same), root=root)["models"]["sc"]
    assert out["sets"]["B"]["device"] == "H200" and "pooled_one_card" not in out

    alone = mc.SeedSet("B", (5, 6), "H100", b.runs, run_devices={"sc": "H200"})
    (root / "b/baseline/environment.jsonl").write_text(json.dumps({"device": "NVIDIA H100 80GB HBM3"}) + "\n")
    out = mc.main(["--out", str(tmp_path / "mc")], sets=(alone,), root=root)["models"]["sc"]
    assert out["pooled_one_card"] == {}
    assert "| `sc` | pooled on one card: no pair ran on one card |" in (tmp_path / "mc.md").read_text()

