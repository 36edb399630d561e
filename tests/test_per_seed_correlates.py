"""The per-seed correlates read-out (benchmarks/probes/per_seed_correlates.py) on a hand-made run directory."""

import json
import math

import numpy as np
import pytest

from benchmarks.probes.per_seed_correlates import correlates, finite_pearson, main, per_seed_stage_means


def _rows(values):
    """values: {stage: [per-iteration per-seed lists]} of one metric 'ppo/x'; plus a row without per_seed."""
    rows = [{"stage": 1, "iteration": 0}]
    for stage, its in values.items():
        for i, v in enumerate(its):
            rows.append({"stage": stage, "iteration": i + 1, "per_seed": {"ppo/x": v}})
    return rows


def test_stage_means_skip_nan_and_rows_without_per_seed():
    rows = _rows({1: [[1.0, 2.0, math.nan], [3.0, 4.0, 5.0]], 3: [[7.0, 8.0, 9.0]]})
    m = per_seed_stage_means(rows, 3)["ppo/x"]
    assert m.shape == (3, 3)
    np.testing.assert_allclose(m[:, 0], [2.0, 3.0, 5.0])  # the NaN skipped: seed 2's mean is its one value
    assert np.isnan(m[:, 1]).all()  # stage 2 logged nothing
    np.testing.assert_allclose(m[:, 2], [7.0, 8.0, 9.0])


def test_stage_means_reject_bad_rows():
    with pytest.raises(ValueError, match="outside"):
        per_seed_stage_means(_rows({4: [[1.0, 2.0]]}), 3)
    with pytest.raises(ValueError, match="seed counts"):
        per_seed_stage_means(_rows({1: [[1.0, 2.0], [1.0, 2.0, 3.0]]}), 3)


def test_finite_pearson_hand_values():
    assert finite_pearson([1, 2, 3], [2, 4, 6]) == pytest.approx(1.0)
    assert finite_pearson([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    # x = (0, 1, 2, 3), y = (0, 1, 0, 1): sum of cross-deviations 1, Sxx 5, Syy 1, so r = 1 / sqrt(5)
    assert finite_pearson([0, 1, 2, 3], [0, 1, 0, 1]) == pytest.approx(1 / math.sqrt(5))
    assert math.isnan(finite_pearson([1, 1, 1], [1, 2, 3]))  # no spread
    assert math.isnan(finite_pearson([1, 2, math.nan], [1, 2, 3]))  # two finite pairs left


def test_correlates_on_a_run_dir(tmp_path):
    # two stages, one maze per column; seed averages after stage 2: 0.5, 0.3, 0.4 (x100 = %)
    nsd = [[[0.2, 0.2], [0.5, 0.5]], [[0.1, 0.1], [0.3, 0.3]], [[0.4, 0.4], [0.4, 0.4]]]
    (tmp_path / "results.json").write_text(json.dumps({"seeds": [7, 8, 9], "nsd_matrix_per_seed": nsd}))
    rows = _rows({1: [[1.0, 2.0, 3.0]], 2: [[50.0, 30.0, 40.0], [52.0, 32.0, 42.0]]})
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    c = correlates(tmp_path)
    assert c["seeds"] == [7, 8, 9]
    np.testing.assert_allclose(c["final_average"], [50.0, 30.0, 40.0])
    np.testing.assert_allclose(c["last_stage_gain"], [30.0, 20.0, 0.0])
    x = c["metrics"]["ppo/x"]
    np.testing.assert_allclose(np.asarray(x["stage_means"])[:, 1], [51.0, 31.0, 41.0])
    assert x["r_final"][1] == pytest.approx(1.0)  # stage 2's metric is the final average plus 1
    assert x["r_final"][0] == pytest.approx(finite_pearson([1, 2, 3], [50, 30, 40]))
    assert x["r_last_gain"][1] == pytest.approx(finite_pearson([51, 31, 41], [30, 20, 0]))
    out = main([f"run={tmp_path}", "--stage", "1", "--out", str(tmp_path / "c.json")])
    assert json.loads((tmp_path / "c.json").read_text())["run"]["seeds"] == [7, 8, 9]
    assert out["run"]["metrics"]["ppo/x"]["r_final"][1] == pytest.approx(1.0)


def test_correlates_refuse_a_run_without_per_seed(tmp_path):
    (tmp_path / "results.json").write_text(json.dumps({"seeds": [0], "nsd_matrix_per_seed": [[[0.1]]]}))
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"stage": 1, "iteration": 1}) + "\n")
    with pytest.raises(ValueError, match="no metrics.jsonl row has per_seed"):
        correlates(tmp_path)
