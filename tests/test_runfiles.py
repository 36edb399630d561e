"""cdan_jax.runfiles (the one formatter of each NSD table) and cdan_jax.paper (the paper's numbers),
on hand-made numbers; and the Table 1 writer that uses both."""

from __future__ import annotations

import gzip
import json
import lzma
import math

import numpy as np
import pytest

from cdan_jax import paper
from cdan_jax.run.results import ZERO_SHOT_NOTE, seed_average_fields, write_results
from cdan_jax.runfiles import maze_curve_names, metrics_path, parse_metrics_rows, read_metrics_text
from cdan_jax.runfiles import fmt, md_header, named_percents, nsd_matrix_markdown, sd_row_markdown

NAMES = ("line", "corner1", "corner2")


def test_nsd_matrix_markdown_exact():
    mat = [[0.5, 0.25, -0.125],
           [0.8, float("nan"), 0.1],
           [None, 1.0, 0.0]]
    assert nsd_matrix_markdown(mat, NAMES) == [
        "| after stage | line | corner1 | corner2 | avg |",
        "|---|---|---|---|---|",
        "| 1 (line) | 50.0 | 25.0 | -12.5 | 20.8 |",
        "| 2 (corner1) | 80.0 | - | 10.0 | 45.0 |",  # the mean of the mazes that have a value
        "| 3 (corner2) | - | 100.0 | 0.0 | 50.0 |",
    ]
    # rows of a partial run, stages given: one row after stage 2 only; a stage past the mazes has no name
    assert nsd_matrix_markdown(np.array([[0.1, 0.2, 0.3]]), NAMES, stages=[2])[2] == "| 2 (corner1) | 10.0 | 20.0 | 30.0 | 20.0 |"
    assert nsd_matrix_markdown([[0.1, 0.2, 0.3]], NAMES, stages=[4])[2] == "| 4 () | 10.0 | 20.0 | 30.0 | 20.0 |"
    assert nsd_matrix_markdown([[None, None, None]], NAMES)[2] == "| 1 (line) | - | - | - | - |"


def test_row_formatters_exact():
    assert md_header(["a", "b"]) == ["| a | b |", "|---|---|"]
    assert sd_row_markdown("de (ours)", [5.384, None, 10.0], "61.50 ± 1.25", "1.44") == \
        "| de (ours) | 5.38 | - | 10.00 | 61.50 ± 1.25 | 1.44 |"
    assert fmt(0.12345, 1, 100) == "12.3" and fmt(None, 2) == "-" and fmt(math.inf, 2) == "-"
    assert named_percents(NAMES, [0.123, -0.05, float("nan")]) == "line 12.3, corner1 -5.0, corner2 -"
    assert named_percents(NAMES, [float("nan"), 0.25, None], skip_undefined=True) == "corner1 25.0"


def test_paper_numbers():
    assert paper.BASELINE_NSD_PERCENT == 57.87 and paper.CDAN_NSD_PERCENT == 76.22
    assert [paper.TABLE1[a].nsd_percent for a in ("baseline", "de", "sc", "de+sc")] == [57.87, 61.50, 66.41, 76.22]
    assert all(len(r.sd_units) == len(paper.TABLE1_MAZES) == 7 for r in paper.TABLE1.values())
    assert paper.table1_json()["de+sc"] == {"sd_units": [6.64, 6.98, 12.04, 7.21, 10.36, 4.00, 10.74],
                                            "nsd_percent": 76.22, "reward": 1.77}


def _results(names, nsd_rows, sd_final) -> dict:
    """A results.json dict as write_results makes it (one seed), from hand-made numbers."""
    return {"mazes": list(names), "nsd_matrix": nsd_rows,
            "final": {n: {"sd_units": v} for n, v in zip(names, sd_final)},
            "average_nsd_percent": 100 * float(np.mean(nsd_rows[-1])), "average_nsd_percent_per_seed": [0.0],
            "average_nsd_percent_std": 0.0, "average_nsd_percent_ci95": None, "mean_return": 1.5}


def test_table1_md_exact(tmp_path):
    from cdan_jax.run.table1 import write_table

    names = paper.TABLE1_MAZES
    nsd = [[0.5] * 7] + [[0.25] * 7] * 6  # all seven stages: a finished run's row label
    payload = write_table(tmp_path, {"baseline": _results(names, nsd, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.125])})
    md = (tmp_path / "table1.md").read_text().splitlines()
    assert "| model | line | corner1 | corner2 | square1 | square2 | maze1 | maze2 | % NSD | % NSD sampled | " \
           "% success | forgetting | reward |" in md
    # no success rates in this results dict: the cell says so
    assert "| baseline (ours) | 1.00 | 2.00 | 3.00 | 4.00 | 5.00 | 6.00 | 7.12 | 25.00 (1 seed) | - | - | - | 1.50 |" in md
    # the paper's row, from cdan_jax.paper: Table 1's seven mazes in its order
    assert "| baseline (paper) | 5.38 | 5.13 | 10.42 | 5.83 | 9.68 | 2.55 | 4.27 | 57.87 | - | - | - | 1.16 |" in md
    dist = [r for r in md if r.startswith("| distance |")]
    header = next(r for r in md if r.startswith("| model |"))
    assert len(dist) == 1 and dist[0].endswith("| - | - | - | - | - |") and dist[0].count("|") == header.count("|")
    assert "| 2 (corner1) | 25.0 | 25.0 | 25.0 | 25.0 | 25.0 | 25.0 | 25.0 | 25.0 |" in md
    assert payload["paper"] == paper.table1_json()
    assert json.loads((tmp_path / "table1.json").read_text())["paper"]["sc"]["nsd_percent"] == 66.41


def test_table1_paired_by_seed_exact(tmp_path):
    """Hand-derived: differences [3, 4, 1] have mean 8/3 and std sqrt(7/3); t(0.975, 2) = 4.302653,
    so the half-width is 4.302653 * 1.527525 / sqrt(3) = 3.7946 and 0 is inside. [5, 6, 7]: 6 ± 2.4841."""
    from cdan_jax.run.table1 import paired_by_seed, write_table

    def res(per_seed, seeds=(0, 1, 2)):
        r = _results(NAMES, [[0.5] * 3], [1.0, 2.0, 3.0])
        return {**r, "seeds": list(seeds), "average_nsd_percent_per_seed": per_seed}

    results = {"baseline": res([60.0, 62.0, 64.0]), "de": res([63.0, 66.0, 65.0]),
               "de+sc": res([65.0, 68.0, 71.0]), "sc": res([61.0, 70.0, 50.0], seeds=(3, 4, 5))}
    paired = paired_by_seed(results)
    assert set(paired) == {"de", "de+sc"}  # sc ran on other seeds: no pairing
    assert paired["de"]["difference_per_seed"] == [3.0, 4.0, 1.0]
    assert math.isclose(paired["de"]["difference_mean"], 8 / 3)
    assert math.isclose(paired["de"]["difference_ci95"], 3.7946, abs_tol=1e-4)
    assert paired["de"]["excludes_zero"] is False
    assert math.isclose(paired["de+sc"]["difference_ci95"], 2.4841, abs_tol=1e-4) and paired["de+sc"]["excludes_zero"]
    one = {"baseline": res([60.0], seeds=(0,)), "de": res([61.0], seeds=(0,))}
    assert paired_by_seed(one)["de"]["difference_ci95"] is None
    assert paired_by_seed({"de": res([61.0])}) == {}
    # a merge may list its seeds in another order, or share only some: matched by seed id
    shuffled = {"baseline": results["baseline"], "de": res([65.0, 63.0, 66.0], seeds=(2, 0, 1)),
                "sc": res([70.0, 50.0, 99.0], seeds=(1, 2, 7))}
    p2 = paired_by_seed(shuffled)
    assert p2["de"]["seeds"] == [0, 1, 2] and p2["de"]["difference_per_seed"] == [3.0, 4.0, 1.0]
    assert p2["sc"]["seeds"] == [1, 2] and p2["sc"]["difference_per_seed"] == [8.0, -14.0]

    payload = write_table(tmp_path, results)
    md = (tmp_path / "table1.md").read_text().splitlines()
    assert "| de | 0, 1, 2 | +3.00, +4.00, +1.00 | +2.67 ± 3.79 | no |" in md
    assert "| de+sc | 0, 1, 2 | +5.00, +6.00, +7.00 | +6.00 ± 2.48 | yes |" in md
    assert not any(r.startswith("| sc |") for r in md)
    assert ("The models ran on different seeds, and each pair below uses the seeds both have: baseline 0, 1, 2; "
            "de 0, 1, 2; de+sc 0, 1, 2; sc 3, 4, 5.") in md
    # the other pairs, the later model minus the earlier: de+sc - de = [2, 2, 6], mean 10/3, std
    # sqrt(16/3), half-width 4.302653 * 2.309401 / sqrt(3) = 5.7369; sc ran on other seeds
    assert "| de+sc − de | 0, 1, 2 | +2.00, +2.00, +6.00 | +3.33 ± 5.74 | no |" in md
    assert set(payload["paired_other_pairs"]) == {"de+sc - de"}
    assert json.loads((tmp_path / "table1.json").read_text())["paired_vs_baseline"] == payload["paired_vs_baseline"]


def test_results_md_exact(tmp_path):
    import dataclasses

    from cdan_jax.config import apply_preset

    cfg = dataclasses.replace(apply_preset("smoke"), algo="de", seeds=(0,))
    names = ("line", "corner1")
    ev = lambda nsd: {"nsd": np.array([nsd]), "sd_m": np.array([[4.0, 2.0]]), "sd_units": np.array([[2.0, 1.0]]),
                      "success_rate": np.zeros((1, 2)), "mean_return": np.full((1, 2), 3.0),
                      "mean_length": np.full((1, 2), 10.0)}
    res = write_results(tmp_path, names, [ev([0.5, 0.125]), ev([0.25, 0.75])], cfg)
    md = (tmp_path / "results.md").read_text().splitlines()
    assert "| de (SD, 2 m units) | 2.00 | 1.00 | 50.00 (1 seed) | 3.00 |" in md
    i = md.index("| after stage | line | corner1 | avg |")
    assert md[i + 2:i + 4] == ["| 1 (line) | 50.0 | 12.5 | 31.2 |", "| 2 (corner1) | 25.0 | 75.0 | 50.0 |"]
    assert "Forgetting (a maze's best NSD from its own stage to the one before the last, minus its final NSD, %, of the seed-mean matrix): line 25.0" in md
    assert "Average forgetting per seed (each seed's own matrix, %): 25.00; mean 25.00." in md
    assert res["forgetting_percent_per_seed"] == [25.0] and res["forgetting_percent_ci95"] is None
    assert "Forgetting per maze, mean of each seed's own (%): line 25.0." in md  # one seed: no interval
    assert res["forgetting_per_maze_ci95"] == {"line": None}
    assert "Zero-shot transfer (NSD on maze i just before stage i, %): corner1 12.5" in md
    assert ZERO_SHOT_NOTE not in md  # the default passes the context raw: zero-shot means what it says
    assert res["paper_baseline_nsd_percent"] == paper.BASELINE_NSD_PERCENT
    write_results(tmp_path, names, [ev([0.5, 0.125]), ev([0.25, 0.75])], cfg.replace(normalize_context=True))
    assert ZERO_SHOT_NOTE in (tmp_path / "results.md").read_text()  # normalised: say what zero-shot means then


def test_success_rate_per_seed_in_results_and_table1(tmp_path):
    """The goal-cell rate beside NSD, hand-derived: final success per seed (line, corner1) [1, .2],
    [.5, .5], [0, .5] averages 60, 50, 25 over the mazes: mean 45, std 18.028, t(2) 4.302653 *
    18.028 / sqrt(3) = 44.78; per maze line 50, corner1 40. A results.json from before the success
    keys: table1.md shows the seed mean of its per-maze `final` rates with no interval, and its
    results.md stays as the older formatter wrote it (no success line)."""
    import dataclasses

    from cdan_jax.config import apply_preset
    from cdan_jax.run.results import SUCCESS_NOTE, results_markdown
    from cdan_jax.run.table1 import write_table

    cfg = dataclasses.replace(apply_preset("smoke"), algo="sc", seeds=(0, 1, 2))
    names = ("line", "corner1")
    succ = [np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]]), np.array([[1.0, 0.2], [0.5, 0.5], [0.0, 0.5]])]
    ev = lambda st: {"nsd": np.full((3, 2), 0.5), "sd_m": np.ones((3, 2)), "sd_units": np.ones((3, 2)),
                     "success_rate": succ[st], "mean_return": np.ones((3, 2)), "mean_length": np.ones((3, 2))}
    res = write_results(tmp_path, names, [ev(0), ev(1)], cfg)
    np.testing.assert_allclose(res["success_matrix"], [[0.5, 0.0], [0.5, 0.4]])
    np.testing.assert_allclose(res["average_success_percent_per_seed"], [60.0, 50.0, 25.0])
    assert math.isclose(res["average_success_percent"], 45.0)
    assert math.isclose(res["average_success_percent_ci95"], 44.78, abs_tol=5e-3)
    md = (tmp_path / "results.md").read_text()
    assert "Goal cell reached at the final evaluation (mean action, % of episodes, mean over seeds): line 50.0, " \
           f"corner1 40.0; average 45.0 ± 44.8. {SUCCESS_NOTE}" in md
    old = {k: v for k, v in res.items() if "success" not in k}
    assert "Goal cell" not in results_markdown(old, cfg)
    with pytest.raises(ValueError, match="success: expected"):
        seed_average_fields("success", np.zeros((3, 2)))
    payload = write_table(tmp_path, {"sc": res, "de": {**old, "algo": "de"}})
    table = (tmp_path / "table1.md").read_text()
    row = lambda algo: next(r for r in table.splitlines() if r.startswith(f"| {algo} (ours)"))
    assert row("sc").split(" | ")[-3] == "45.0 ± 44.8" and row("de").split(" | ")[-3] == "45.0"
    assert SUCCESS_NOTE in table
    np.testing.assert_allclose(payload["models"]["sc"]["success_percent_per_seed"], [60.0, 50.0, 25.0])
    assert payload["models"]["de"]["success_percent_ci95"] is None


def test_results_md_rebuilds_from_results_json(tmp_path):
    """results.md has one formatter: the text write_results wrote comes back from results.json alone,
    also from a results.json written before its interval and per-seed forgetting fields (derived
    again from nsd_matrix_per_seed), and `rebuild_results_md` rewrites an old file with the 95%
    interval where the population std stood."""
    import dataclasses

    from cdan_jax.config import apply_preset
    from cdan_jax.run.results import rebuild_results_md, results_markdown

    cfg = dataclasses.replace(apply_preset("smoke"), algo="baseline", seeds=(0, 1, 2))
    names = ("line", "corner1")
    m = np.array([[[0.8, 0.1], [0.6, 0.6]], [[0.3, 0.1], [0.9, 0.2]], [[0.5, 0.0], [0.4, 0.3]]])  # [S, stages, mazes]
    ev = lambda st: {"nsd": m[:, st], "sd_m": np.ones((3, 2)), "sd_units": np.ones((3, 2)),
                     "success_rate": np.zeros((3, 2)), "mean_return": np.ones((3, 2)), "mean_length": np.ones((3, 2))}
    write_results(tmp_path, names, [ev(0), ev(1)], cfg)
    md = (tmp_path / "results.md").read_text()
    res = json.loads((tmp_path / "results.json").read_text())
    assert results_markdown(res, cfg) == md
    old = {k: v for k, v in res.items() if not k.startswith("forgetting_per") and k not in (
        "average_nsd_percent_ci95", "forgetting_percent_ci95")}
    assert "forgetting_percent_per_seed" not in old and results_markdown(old, cfg) == md
    # final NSD per seed: 0.6, 0.55, 0.35 -> mean 50.00, t(2) 4.302653 * std 13.2288 / sqrt(3) = 32.86
    assert "| baseline (SD, 2 m units) | 1.00 | 1.00 | 50.00 ± 32.86 | 1.00 |" in md
    # forgetting per seed (line only): 0.2, -0.6, 0.1 -> mean -10, std 43.589, t(2) * 43.589 / sqrt(3) = 108.28
    assert "Average forgetting per seed (each seed's own matrix, %): 20.00, -60.00, 10.00; mean -10.00 ± 108.28 (95% interval)." in md
    # a run of the old formatter, normalised as runs were before the fields existed: rewritten, with the note
    (tmp_path / "results.md").write_text(md.replace("50.00 ± 32.86", "50.00 ± 10.80"))
    (tmp_path / "results.json").write_text(json.dumps(old))
    legacy = {k: v for k, v in cfg.to_dict().items() if k not in ("normalize_context", "normalize_position")}
    (tmp_path / "config.json").write_text(json.dumps(legacy))
    text = rebuild_results_md(tmp_path)
    assert (tmp_path / "results.md").read_text() == text == md + "\n" + ZERO_SHOT_NOTE + "\n"


@pytest.mark.parametrize("suffix, compress", [(".gz", gzip.compress), (".xz", lzma.compress)])
def test_metrics_file_plain_or_compressed(tmp_path, suffix, compress):
    """A committed run keeps metrics.jsonl compressed (xz; gzip in older commits): the readers get
    the same text, the plain file first where both exist, and a stream cut short gives the lines
    before the cut."""
    text = "".join(json.dumps({"iteration": i, "x": i * 0.5}) + "\n" for i in range(2000))
    plain, packed = tmp_path / "plain", tmp_path / "packed"
    plain.mkdir(), packed.mkdir()
    (plain / "metrics.jsonl").write_text(text)
    (packed / f"metrics.jsonl{suffix}").write_bytes(compress(text.encode()))
    assert read_metrics_text(plain) == read_metrics_text(packed) == text
    assert metrics_path(packed).name == f"metrics.jsonl{suffix}"
    assert read_metrics_text(tmp_path) is None and metrics_path(tmp_path) is None
    (packed / "metrics.jsonl").write_text("plain wins\n")
    assert read_metrics_text(packed) == "plain wins\n"
    cut = tmp_path / "cut"
    cut.mkdir()
    blob = compress(text.encode())
    (cut / f"metrics.jsonl{suffix}").write_bytes(blob[: len(blob) // 2])
    got = read_metrics_text(cut)
    assert 0 < len(got) < len(text) and text.startswith(got)


def test_metrics_xz_wins_over_gz(tmp_path):
    """A run directory converted from .gz to .xz that kept both reads the .xz."""
    (tmp_path / "metrics.jsonl.gz").write_bytes(gzip.compress(b"old\n"))
    (tmp_path / "metrics.jsonl.xz").write_bytes(lzma.compress(b"new\n"))
    assert read_metrics_text(tmp_path) == "new\n"


def test_parse_metrics_rows_skips_and_counts_unreadable_lines():
    """The one metrics parser: NaN / Infinity read back as floats, blank lines ignored, a cut line
    and a non-object line counted as skipped, the rows after them kept."""
    text = ('{"iteration": 1, "x": NaN}\n\n{"iteration": 2, "x": Infinity}\n[1, 2]\n'
            '{"iteration": 3, "x": -0.25}\n{"iteration": 4, "x"')
    rows, skipped = parse_metrics_rows(text)
    assert [r["iteration"] for r in rows] == [1, 2, 3] and skipped == 2
    assert math.isnan(rows[0]["x"]) and rows[1]["x"] == math.inf and rows[2]["x"] == -0.25
    assert parse_metrics_rows("") == ([], 0)


def test_forgetting_per_seed_against_mean_matrix(tmp_path):
    """Hand-derived, two seeds x 3 stages x 2 mazes (fractions). Seed 0 peaks on maze 0 after
    stage 1 (0.8, final 0.4), seed 1 after stage 2 (0.9, final 0.5); maze 1's best before the end
    is stage 2's (0.6 / 0.2, finals 0.5 / 0.4). Per seed: ((0.8-0.4) + (0.6-0.5)) / 2 = 25% and
    ((0.9-0.5) + (0.2-0.4)) / 2 = 10%. The seed-mean matrix peaks on maze 0 at stage 2
    (mean(0.6, 0.9) = 0.75 > mean(0.8, 0.3)), so its forgetting is ((0.75-0.45) + (0.4-0.45)) / 2
    = 12.5%, below the per-seed mean of 17.5%: the two are different quantities."""
    from cdan_jax.run.results import continual_metrics, forgetting_percent_per_seed
    from cdan_jax.run.table1 import paired_by_seed, seed_forgetting, write_table

    m = np.array([[[0.8, 0.1], [0.6, 0.6], [0.4, 0.5]],
                  [[0.3, 0.1], [0.9, 0.2], [0.5, 0.4]]])
    np.testing.assert_allclose(forgetting_percent_per_seed(m), [25.0, 10.0])
    np.testing.assert_allclose(100 * np.nanmean(continual_metrics(m.mean(0))["forgetting"]), 12.5)
    assert forgetting_percent_per_seed(m[:, :1]) is None  # one stage: nothing to forget yet
    with pytest.raises(ValueError, match="seeds, stages, mazes"):
        forgetting_percent_per_seed(m[0])

    names = ("line", "corner1")
    def res(mat, seeds=(0, 1)):
        r = _results(names, np.asarray(mat).mean(0).tolist(), [1.0, 2.0])
        return {**r, "seeds": list(seeds), "nsd_matrix_per_seed": np.asarray(mat).tolist(),
                "average_nsd_percent_per_seed": [50.0, 50.0]}
    worse = m.copy(); worse[:, 2, 0] -= 0.1  # maze 0 ends 0.1 lower on both seeds: +5 points each
    results = {"baseline": res(m), "sc": res(worse), "de": {**res(m), "nsd_matrix_per_seed": None}}
    assert seed_forgetting(results["baseline"]) == pytest.approx([25.0, 10.0])
    pf = paired_by_seed(results, per_seed=seed_forgetting)
    assert set(pf) == {"sc"} and pf["sc"]["difference_per_seed"] == pytest.approx([5.0, 5.0])
    assert pf["sc"]["difference_ci95"] == pytest.approx(0.0) and pf["sc"]["excludes_zero"]
    write_table(tmp_path, results)
    md = (tmp_path / "table1.md").read_text().splitlines()
    # 17.5 ± t(0.975, 1) * std([25, 10]) / sqrt(2) = 12.706205 * 10.606602 / 1.414214 = 95.30
    assert any(r.startswith("| baseline (ours) |") and "| 17.50 ± 95.30 |" in r for r in md)
    assert any(r.startswith("| de (ours) |") and r.endswith("| - | - | 1.50 |") for r in md)
    assert "| sc | 0, 1 | +5.00, +5.00 | +5.00 ± 0.00 | yes |" in md
    assert any("(1 more comparison, with no correction for the others: it clears 0" in r for r in md)  # de − sc
    t = json.loads((tmp_path / "table1.json").read_text())
    assert t["models"]["sc"]["forgetting_percent"] == pytest.approx(22.5)
    assert set(t["forgetting_paired_vs_baseline"]) == {"sc"}


def test_ci95_or_none_hand_derived():
    """The one interval helper of results.json and table1: t(0.975, 2) * std([1, 2, 6]) / sqrt(3)
    = 4.302653 * 2.645751 / 1.732051 = 6.5725; None (not NaN) for one seed, for JSON and the cells."""
    from cdan_jax.run.results import ci95_half_width, ci95_or_none

    assert ci95_or_none([1.0, 2.0, 6.0]) == pytest.approx(6.5725, abs=1e-4)
    assert ci95_or_none([3.0]) is None
    assert math.isnan(ci95_half_width([3.0]))


def test_results_forgetting_per_maze_per_seed(tmp_path):
    """Two seeds x 3 stages x 2 mazes, hand-derived (the matrices of the test above). line: seed 0
    max(0.8, 0.6) - 0.4, seed 1 max(0.3, 0.9) - 0.5: 40, 40 points. corner1 (its best before the
    end is stage 2's): 0.6 - 0.5 and 0.2 - 0.4: +10, -20; mean -5 ± t(0.975, 1) * 21.2132 / 1.4142
    = 12.706205 * 15 = 190.59."""
    import dataclasses

    from cdan_jax.config import apply_preset

    cfg = dataclasses.replace(apply_preset("smoke"), algo="baseline", seeds=(0, 1))
    names = ("line", "corner1")
    m = np.array([[[0.8, 0.1], [0.6, 0.6], [0.4, 0.5]],
                  [[0.3, 0.1], [0.9, 0.2], [0.5, 0.4]]])
    ev = lambda st: {"nsd": m[:, st], "sd_m": np.ones((2, 2)), "sd_units": np.ones((2, 2)),
                     "success_rate": np.zeros((2, 2)), "mean_return": np.ones((2, 2)), "mean_length": np.ones((2, 2))}
    res = write_results(tmp_path, names, [ev(0), ev(1), ev(2)], cfg)
    assert res["forgetting_per_maze_per_seed"] == {"line": pytest.approx([40.0, 40.0]),
                                                   "corner1": pytest.approx([10.0, -20.0])}
    assert res["forgetting_per_maze_seed_mean"] == {"line": pytest.approx(40.0), "corner1": pytest.approx(-5.0)}
    assert res["forgetting_per_maze_ci95"]["line"] == pytest.approx(0.0)
    assert res["forgetting_per_maze_ci95"]["corner1"] == pytest.approx(190.59, abs=0.01)
    md = (tmp_path / "results.md").read_text().splitlines()
    assert "Forgetting per maze, mean of each seed's own ± 95% interval (%): line 40.0 ± 0.0, corner1 -5.0 ± 190.6." in md


def test_maze_curve_names_number_a_repeated_maze_by_its_stage():
    assert maze_curve_names(["line", "corner1", "maze2"]) == ["line", "corner1", "maze2"]
    assert maze_curve_names(["line", "corner1", "line"]) == ["line_1", "corner1", "line_3"]


def test_environment_lines_append_and_git_commit(tmp_path):
    """environment.jsonl gains one whole line per start and keeps the earlier ones; the commit is
    read from a checkout and is None outside one."""
    import shutil
    import subprocess

    from cdan_jax.provenance import git_commit
    from cdan_jax.runfiles import ENVIRONMENT_FILE, append_environment

    first = append_environment(tmp_path, "fresh")
    append_environment(tmp_path, "resume")
    lines = [json.loads(x) for x in (tmp_path / ENVIRONMENT_FILE).read_text().splitlines()]
    assert [x["start"] for x in lines] == ["fresh", "resume"] and lines[0] == first
    assert set(first) >= {"device", "platform", "versions", "xla_flags", "git_commit", "command", "time_utc"}
    assert git_commit(tmp_path) is None  # not a checkout
    if shutil.which("git") is None:
        pytest.skip("no git here")
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run(git + ["init", "-q"], check=True)
    (repo / "a.txt").write_text("1\n")
    subprocess.run(git + ["add", "a.txt"], check=True)
    subprocess.run(git + ["commit", "-q", "-m", "a"], check=True)
    head = subprocess.run(git + ["rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout.strip()
    assert git_commit(repo) == git_commit(repo / "a.txt") == head and len(head) == 40
    (repo / "a.txt").write_text("2\n")  # a tracked file changed: the run is not that commit
    assert git_commit(repo) == head + "+dirty"
