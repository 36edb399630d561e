"""The metrics.jsonl row of one training iteration (`cdan_jax.run.loop.iteration_row`)."""

import json
import math

import numpy as np

from cdan_jax.run.loop import PER_SEED_KEYS, PER_SEED_PREFIXES, iteration_row

NAN = float("nan")


def _metrics(S):
    """Hand-made compiled-call metrics, [S, 2 iterations] each; seed s, iteration j."""
    base = np.arange(S, dtype=np.float32)[:, None] + np.array([[0.0, 10.0]], np.float32)
    ret = base.copy()
    ret[0, 1] = NAN  # seed 0 ended no episode in iteration 2
    fell = base / 20
    fell[0, 1] = NAN  # a gappy episode statistic, NaN for that seed too
    return {"ppo/approx_kl": base / 100, "disc/disc_accuracy": base / 10, "episode/return": ret,
            "episode/fell": fell, "episode/fell_late": base, "env/progress_per_step": base * 3,
            "env/reward_per_step": base + 0.5, "maze/line/success": np.full((S, 2), NAN, np.float32)}


def test_the_row_holds_seed_means_gaps_and_the_per_seed_values():
    m = _metrics(3)
    row = iteration_row(m, 1, {"stage": 2, "iteration": 7})
    assert (row["stage"], row["iteration"]) == (2, 7)
    assert math.isclose(row["ppo/approx_kl"], (10 + 11 + 12) / 3 / 100, rel_tol=1e-6)
    assert math.isclose(row["env/reward_per_step"], 11.5, rel_tol=1e-6)
    # gappy: the mean over the seeds that have a value; NaN where none has
    assert math.isclose(row["episode/return"], (11 + 12) / 2, rel_tol=1e-6)
    assert math.isnan(row["maze/line/success"])
    assert row["episode/return_per_seed"][1:] == [11.0, 12.0] and math.isnan(row["episode/return_per_seed"][0])
    per = row["per_seed"]
    # the returns per seed are episode/return_per_seed already; the reward, the per-maze curves and a name
    # that only begins like a kept one are not kept
    assert set(per) == {"ppo/approx_kl", "disc/disc_accuracy", "episode/fell", "env/progress_per_step"}
    assert all(k.startswith(PER_SEED_PREFIXES) or k in PER_SEED_KEYS for k in per)
    np.testing.assert_allclose(per["ppo/approx_kl"], [0.10, 0.11, 0.12], rtol=1e-6)
    np.testing.assert_allclose(per["disc/disc_accuracy"], [1.0, 1.1, 1.2], rtol=1e-6)
    np.testing.assert_allclose(per["env/progress_per_step"], [30.0, 33.0, 36.0], rtol=1e-6)
    assert math.isnan(per["episode/fell"][0]) and per["episode/fell"][1:] == [0.55, 0.6]  # 7 digits: 0.55, not 0.550000011920929
    assert math.isclose(row["episode/fell"], (0.55 + 0.6) / 2, rel_tol=1e-6)
    # the per-seed values are what the mean was taken over
    assert math.isclose(float(np.mean(per["ppo/approx_kl"])), row["ppo/approx_kl"], rel_tol=1e-6)
    back = json.loads(json.dumps(row))  # one JSON line, as the loop writes it; NaN as its bare token
    assert math.isnan(back["per_seed"]["episode/fell"][0])


def test_a_one_seed_row_has_no_per_seed_block():
    row = iteration_row(_metrics(1), 0, {"iteration": 1})
    assert "per_seed" not in row and row["episode/return_per_seed"] == [0.0]
    assert row["ppo/approx_kl"] == 0.0
