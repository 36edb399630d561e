"""benchmarks/probes/stage_behaviour.py on a hand-made metrics.jsonl: each column's window and mean."""

import json
import math

import pytest

from benchmarks.probes.stage_behaviour import COLUMNS, behaviour, main


def _run(tmp_path, name="run"):
    d = tmp_path / name
    d.mkdir()
    rows = []
    for stage, maze in ((1, "line"), (2, "maze1")):
        for it in range(5):
            rows.append({"stage": stage, "maze": maze, "episode/count": it, "episode/fell": 0.5,
                         "episode/success": 0.1 * it, f"maze/{maze}/progress_per_step": 10.0 * stage + it,
                         "episode/return": float("nan") if it == 4 else 100.0 + it,
                         "ppo/value_loss": float(it), "ppo/approx_kl": 0.01 * stage})
    text = "\n".join(json.dumps(r) for r in rows)
    (d / "metrics.jsonl").write_text(text + '\n{"stage": 2, "epis')  # cut off, as by a killed run
    return d


def test_last_and_stage_windows_by_hand(tmp_path):
    run = _run(tmp_path)
    names = [h for h, _, _ in COLUMNS]
    got = dict(zip(names, behaviour(run, stage=2, last=2)))
    # the last 2 iterations of stage 2 (it 3, 4): count 3.5, success 0.35, maze1 progress 23.5;
    # the return skips the NaN of it 4; value loss and KL over all 5 iterations of stage 2
    assert got == pytest.approx({"ended/it": 3.5, "fell": 0.5, "success": 0.35, "progress/step": 23.5,
                                 "return": 103.0, "value loss": 2.0, "KL": 0.02})
    assert behaviour(run, stage=1, last=5)[3] == pytest.approx(12.0)  # line's progress in stage 1


def test_a_maze_listed_twice_reads_its_stage_curve(tmp_path):
    d = tmp_path / "twice"
    d.mkdir()
    rows = [{"stage": stage, "maze": "line", f"maze/line_{stage}/progress_per_step": float(stage)}
            for stage in (1, 2) for _ in range(3)]  # the curriculum line, line: curves line_1, line_2
    (d / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    assert [behaviour(d, stage=s, last=3)[3] for s in (1, 2)] == [1.0, 2.0]


def test_cli_prints_each_run_and_the_row_mean(tmp_path, capsys):
    a, b = _run(tmp_path, "a"), _run(tmp_path, "b")
    main([f"x={a},{b}", "--stage", "1", "--last", "1"])
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[1] for ln in lines[2:]] == ["a", "b", "mean"]
    assert float(lines[-1].split()[2]) == 4.0  # episodes ended in stage 1's last iteration
    with pytest.raises(SystemExit, match="no metrics rows of stage 3"):
        main([f"x={a}", "--stage", "3"])
    assert not math.isnan(float(lines[-1].split()[3]))
