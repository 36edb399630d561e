"""Bad input is refused in one line naming the option or file, before anything compiles.

Everything here runs without a compile: train.py's checks come before the run directory
is created, so each case also asserts that no run directory was left behind.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import train as train_cli
from cdan_jax.analysis import report
from cdan_jax.config import PRESETS, TrainConfig, apply_preset
from cdan_jax.env import maze_cli
from cdan_jax.env import mazes as mazes_lib

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------- train.py settings
@pytest.mark.parametrize("args, message", [
    (["--learning-rate", "-1"], "error: --learning-rate must be > 0; got -1.0"),
    (["--gamma", "1.5"], "error: --gamma must be in (0, 1]; got 1.5"),
    (["--gae-lambda", "0"], "error: --gae-lambda must be in (0, 1]; got 0.0"),
    (["--clip-eps", "0"], "error: --clip-eps must be > 0; got 0.0"),
    (["--hidden-sizes", "0,0"], "error: --hidden-sizes must be positive widths; got 0,0"),
    (["--hidden-sizes", ""], "error: --hidden-sizes needs at least one layer width (e.g. 64,64)"),
    (["--buffer-capacity", "4"], "error: --buffer-insert 8 exceeds --buffer-capacity 4"),
    (["--seeds", "0,,1"], "error: argument --seeds: cannot read '0,,1' as comma-separated ints"),
    (["--sc-reduction", "sum", "--sc-loss", "soft_label"],
     "error: --sc-reduction sum reduces the hidden_l2 term: use it with --sc-loss hidden_l2"),
    (["--eval-steps", "-5"], "error: --eval-steps must be >= 0 (0 = --episode-length); got -5"),
    (["--context-random-size", "-1"], "error: --context-random-size must be >= 0"),
    (["--wall-rays", "-3"], "error: --wall-rays must be >= 0 (0 = off); got -3"),
    (["--wall-condim", "2"], "error: --wall-condim must be one of 1, 3, 4, 6; got 2"),
    (["--foot-slots", "-1"], "error: --foot-slots must be >= 0 (0 = as many as the torso); got -1"),
    (["--episode-length", "0"], "error: --episode-length must be >= 1"),
    (["--progress-scale", "nan"], "error: --progress-scale must be a finite number; got nan"),
    (["--devices", "4"], "error: --devices 4 but only 1 device (cpu) is present"),
    (["--seeds", "-1"], "error: --seeds must be in [0, 2^32)"),
    (["--desired-kl", "-0.01"], "error: --desired-kl must be >= 0 (0 = off); got -0.01"),
    (["--lr-decay", "maybe"], "error: argument --lr-decay: cannot read 'maybe' as bool"),
    (["--num-envs", "lots"], "error: argument --num-envs: "),
    (["--no-such-flag"], "error: unrecognized arguments: --no-such-flag"),
    (["--desired-kl", "0.01"], "error: --desired-kl 0.01 sets the learning rate from the KL: use it with --lr-decay false"),
])
def test_bad_setting_is_one_line_exit_2_and_no_run_dir(args, message, capsys, tmp_path):
    run = tmp_path / "r"
    rc = train_cli.main(["--preset", "smoke", "--run-dir", str(run)] + args)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith(message) and err.count("\n") == 1, err
    assert not run.exists() and list(tmp_path.iterdir()) == []


def test_every_preset_and_the_defaults_validate():
    TrainConfig().validate()
    for name in PRESETS:
        apply_preset(name).validate()


def test_run_dir_that_is_a_file(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert train_cli.main(["--preset", "smoke", "--run-dir", str(f)]) == 2
    assert capsys.readouterr().err == f"error: --run-dir {f} is a file, not a directory\n"
    assert train_cli.main(["--preset", "smoke", "--run-dir", str(f / "sub")]) == 2
    assert capsys.readouterr().err == f"error: --run-dir {f / 'sub'}: {f} is a file, not a directory\n"
    assert train_cli.main(["--resume", str(f)]) == 2  # the flag the user gave is the one named
    assert capsys.readouterr().err == f"error: --resume {f} is a file, not a directory\n"
    assert f.read_text() == "x"


def test_binary_or_bom_curriculum(capsys, tmp_path):
    cur = tmp_path / "bin.curriculum"
    cur.write_bytes(b"line\n\xff\xfe\x00corner1\n")
    run = tmp_path / "r"
    assert train_cli.main(["--preset", "smoke", "--curriculum", str(cur), "--run-dir", str(run)]) == 2
    assert capsys.readouterr().err == f"error: {cur}: not a UTF-8 text curriculum file (byte 0xff at offset 5)\n"
    assert not run.exists()
    bom = tmp_path / "bom.curriculum"
    bom.write_bytes(b"\xef\xbb\xbf" + f"{mazes_lib.MAZES_DIR / 'line.maze'}\n".encode())
    assert [m.name for m in mazes_lib.load_curriculum(bom)] == ["line"]


def _saved_run(tmp_path) -> Path:
    run = tmp_path / "saved"
    run.mkdir()
    cfg = apply_preset("smoke")
    (run / "config.json").write_text(json.dumps(dict(cfg.to_dict(), run_dir=str(run))))
    return run


def test_resume_refuses_flags_that_change_the_run(capsys, tmp_path):
    run = _saved_run(tmp_path)
    before = sorted(p.name for p in run.iterdir())
    assert train_cli.main(["--resume", str(run), "--algo", "de", "--num-envs", "32"]) == 2
    err = capsys.readouterr().err
    assert err == (f"error: --resume continues {run} with its saved settings; these flags would change it: "
                   "--algo de (saved: baseline), --num-envs 32 (saved: 16)\n")
    assert train_cli.main(["--resume", str(run), "--preset", "gpu"]) == 2
    assert "--preset gpu (saved: smoke)" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == before  # nothing written


def test_resume_with_truncated_config_json(capsys, tmp_path):
    run = _saved_run(tmp_path)
    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text[: len(text) // 2])
    assert train_cli.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --resume {run}: cannot read {run / 'config.json'} (") and err.count("\n") == 1


def test_help_lists_each_default_once_and_the_presets(capsys):
    assert train_cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "(default: mazes/cam.curriculum)" in out
    for action in train_cli.build_parser()._actions:  # each option names its default once
        assert (action.help or "").count("(default") <= 1 and "default" not in (action.help or "").split("(default")[0], action.help
    assert "presets may change it" not in out
    for name in PRESETS:
        assert f"  {name}: " in out
    assert "--num-envs 4096" in out  # what the gpu preset changes


def test_print_config_shows_the_resolved_config_and_exits(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default run directory would be runs/... under the cwd
    assert train_cli.main(["--preset", "paper", "--num-envs", "16", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["preset"] == "paper" and cfg["num_envs"] == 16 and cfg["learning_rate"] == 1e-3
    assert cfg["curriculum"] == str(mazes_lib.DEFAULT_CURRICULUM)  # the file, not "" for the default
    assert list(tmp_path.iterdir()) == []  # nothing created
    # `--print-config | head`, `--help | head`: stdout a pipe whose reader has gone ends the CLI
    # without a traceback (a plain write there raises BrokenPipeError): status 1 (the Python docs'
    # recipe), and 0 for --help, whose writes argparse's own _print_message already guards
    for flag, status in (("--print-config", 1), ("--help", 0)):
        r_end, w_end = os.pipe()
        os.close(r_end)
        try:
            r = subprocess.run([sys.executable, "train.py", flag], cwd=REPO, stdout=w_end,
                               stderr=subprocess.PIPE, text=True, timeout=120)
        finally:
            os.close(w_end)
        assert r.returncode == status and "Traceback" not in r.stderr and "Broken" not in r.stderr, (flag, r.stderr)
    shaft = REPO / "benchmarks" / "probes" / "shaft.curriculum"
    assert train_cli.main(["--curriculum", str(shaft), "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["curriculum"] == str(shaft)


# ---------------------------------------------------------------------- maze files
def test_maze_binary_bom_and_missing_output_dir(tmp_path):
    binary = tmp_path / "bin.maze"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(mazes_lib.MazeError, match=rf"^{binary}: not a UTF-8 text maze file \(byte 0x80 at offset 128\)$"):
        mazes_lib.load_maze(binary)
    bom = tmp_path / "bom.maze"
    bom.write_bytes(b"\xef\xbb\xbf" + (mazes_lib.MAZES_DIR / "line.maze").read_bytes())
    assert mazes_lib.load_maze(bom).walls.tolist() == mazes_lib.resolve_maze("line").walls.tolist()
    r = subprocess.run([sys.executable, "-m", "cdan_jax.env.maze_cli", "check", str(binary)], capture_output=True,
                       text=True, cwd=REPO, timeout=120)
    assert r.returncode == 1 and r.stderr == f"error: {binary}: not a UTF-8 text maze file (byte 0x80 at offset 128)\n"
    assert maze_cli.main(["show", "line", "--out", str(tmp_path / "missing" / "x.png")]) == 1


def test_show_caps_the_image_of_a_big_maze(tmp_path, capsys):
    from PIL import Image

    n = 80  # big enough to be capped, small enough to draw in a few seconds
    rows = ["#" * n] + ["#" + "." * (n - 2) + "#" for _ in range(n - 2)] + ["#" * n]
    rows[1] = "#S" + rows[1][2:]
    rows[-2] = rows[-2][:-2] + "G#"
    (tmp_path / "big.maze").write_text("\n".join(rows) + "\n")
    out = tmp_path / "big.png"
    assert maze_cli.main(["show", str(tmp_path / "big.maze"), "--out", str(out)]) == 0
    assert f"image capped at {maze_cli.SHOW_MAX_PX} px" in capsys.readouterr().out
    with Image.open(out) as im:
        assert max(im.size) <= maze_cli.SHOW_MAX_PX


def test_maze_loader_fuzz_loads_or_raises_maze_error(tmp_path):
    """Random bytes and random grids: a Maze or the loader's own MazeError, never anything else."""
    rng = np.random.default_rng(12)
    alphabet = list("#.SG \t;x\n\r") + ["\ufeff", "\x00", "é"]
    loaded = 0
    for i in range(300):
        if i % 3 == 0:
            data = rng.integers(0, 256, rng.integers(0, 200)).astype(np.uint8).tobytes()
        elif i % 3 == 1:
            data = "".join(rng.choice(alphabet, rng.integers(0, 120))).encode("utf-8")
        else:  # a walled grid with a random inside: often valid, sometimes unreachable or ragged
            h, w = rng.integers(3, 9, 2)
            g = np.where(rng.random((h, w)) < 0.3, "#", ".")
            g[0], g[-1], g[:, 0], g[:, -1] = "#", "#", "#", "#"
            for ch in "SG":
                if rng.random() < 0.95:
                    g[rng.integers(1, h - 1), rng.integers(1, w - 1)] = ch
            lines = ["".join(r) for r in g]
            if rng.random() < 0.1:
                lines[rng.integers(len(lines))] += "."
            data = ("\n".join(lines) + "\n").encode()
        p = tmp_path / f"f{i}.maze"
        p.write_bytes(data)
        try:
            mazes_lib.load_maze(p)
            loaded += 1
        except mazes_lib.MazeError as e:
            assert str(e).startswith(f"{p}: ") and "\n" not in str(e)
    assert loaded > 10  # the grid cases do load


# ---------------------------------------------------------------------- report
def test_report_on_truncated_results_json_is_one_line_nonzero(tmp_path, capsys):
    from test_report import write_run

    run = write_run(tmp_path / "run")
    text = (run / "results.json").read_text()
    (run / "results.json").write_text(text[: len(text) // 2])
    assert report.main([str(run)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"report: {run / 'results.json'} is not valid JSON (") and err.count("\n") == 1
