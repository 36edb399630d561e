"""What a kill must not break, on small inputs (no training): files replaced whole, a resumed
run's results equal to an uninterrupted run's byte for byte, device checks before the run
directory, and the flags a resume may change."""

import json

import jax
import numpy as np
import pytest

import train as train_cli
from cdan_jax import runfiles
from cdan_jax.config import ConfigError, apply_preset, check_devices
from cdan_jax.run.loop import restore_evals
from cdan_jax.run.results import SAMPLED_RESULT_KEYS, STAGE_RESULT_KEYS, write_results


def test_a_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "results.json"
    runfiles.write_text_atomic(path, "old\n")
    npz = tmp_path / "diversity.npz"
    runfiles.save_npz_atomic(npz, a=np.arange(3))

    def torn_write(fh, **arrays):  # a kill after half the bytes: here, an exception at that point
        fh.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", torn_write)
    with pytest.raises(KeyboardInterrupt):
        runfiles.save_npz_atomic(npz, a=np.arange(5))
    with np.load(npz) as z:  # the old file, whole: a resume that skips existing files trusts it
        np.testing.assert_array_equal(z["a"], np.arange(3))

    monkeypatch.setattr(runfiles.os, "replace", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        runfiles.write_text_atomic(path, "new\n")
    assert path.read_text() == "old\n"
    monkeypatch.undo()
    runfiles.write_text_atomic(path, "a\r\nb\n")  # the text as given: csv's \r\n stays
    assert path.read_bytes() == b"a\r\nb\n"
    runfiles.save_npz_atomic(npz, b=np.ones(2))  # the name as given: numpy appends no second .npz
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix != ".tmp") == ["diversity.npz", "results.json"]


def test_restored_evals_give_the_uninterrupted_results_byte_for_byte(tmp_path):
    """The checkpoint keeps the per-stage evaluations as JSON lists; restored, they must write the
    same results.* as the live float32 arrays (2 seeds, values that float64 would round apart)."""
    rng = np.random.default_rng(0)
    cfg = apply_preset("smoke").replace(seeds=(0, 1))
    names = ["line", "corner1", "corner2"]
    keys = STAGE_RESULT_KEYS + SAMPLED_RESULT_KEYS
    live = [{k: rng.uniform(-0.2, 1.0, (2, 3)).astype(np.float32) for k in keys} for _ in range(3)]
    saved = json.loads(json.dumps([{k: v.tolist() for k, v in e.items()} for e in live]))  # as progress holds them
    restored = restore_evals(saved)
    assert all(v.dtype == np.float32 for e in restored for v in e.values())
    (tmp_path / "live").mkdir()
    (tmp_path / "resumed").mkdir()
    write_results(tmp_path / "live", names, live, cfg)
    write_results(tmp_path / "resumed", names, restored, cfg)
    for f in ("results.json", "results.csv", "results.md"):
        assert (tmp_path / "live" / f).read_bytes() == (tmp_path / "resumed" / f).read_bytes(), f
    # what np.asarray alone (float64) gave: the average differs, which is what the fix is for
    (tmp_path / "f64").mkdir()
    write_results(tmp_path / "f64", names, [{k: np.asarray(v) for k, v in e.items()} for e in saved], cfg)
    assert (tmp_path / "f64" / "results.json").read_bytes() != (tmp_path / "live" / "results.json").read_bytes()


@pytest.fixture
def two_devices(monkeypatch):
    monkeypatch.setattr(jax, "process_count", lambda: 1)
    monkeypatch.setattr(jax, "local_devices", lambda: [object(), object()])


def test_envs_not_divisible_by_all_devices_is_one_line_before_the_run_dir(two_devices, tmp_path, capsys):
    cfg = apply_preset("smoke").replace(num_envs=9, num_minibatches=3)
    with pytest.raises(ConfigError, match=r"--num-envs 9 is not divisible by the 2 devices in use "
                                          r"\(--devices 0 uses all 2 present\); pass --devices 1"):
        check_devices(cfg)
    check_devices(cfg.replace(devices=1))  # one device divides anything
    check_devices(cfg.replace(num_envs=12))
    run = tmp_path / "r"
    assert train_cli.main(["--preset", "smoke", "--num-envs", "9", "--num-minibatches", "3",
                           "--run-dir", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --num-envs 9 is not divisible by the 2 devices") and err.count("\n") == 1
    assert not run.exists()


def test_resume_may_change_devices_and_the_watchdog_only(tmp_path, capsys):
    run = tmp_path / "saved"
    run.mkdir()
    cfg = apply_preset("smoke")
    (run / "config.json").write_text(json.dumps(dict(cfg.to_dict(), run_dir=str(run))))
    args = train_cli.build_parser().parse_args(["--resume", str(run), "--devices", "1", "--stall-timeout-s", "0"])
    got, _ = train_cli.resume_config(args)
    assert (got.devices, got.stall_timeout_s) == (1, 0.0)
    same = lambda c: {k: v for k, v in c.to_dict().items() if k not in ("devices", "stall_timeout_s", "run_dir")}  # noqa: E731
    assert same(got) == same(cfg)
    args = train_cli.build_parser().parse_args(["--resume", str(run), "--devices", "1", "--num-envs", "32"])
    with pytest.raises(ConfigError, match=r"would change it: --num-envs 32 \(saved: 16\)$"):
        train_cli.resume_config(args)


def test_a_run_directory_in_use_is_refused_in_one_line(tmp_path, capsys):
    from cdan_jax.run.directory import LOCK_FILE, lock_run_dir

    first = lock_run_dir(tmp_path)  # another process training here (flock: a second open conflicts)
    with pytest.raises(ConfigError, match=f"is in use by another training process \\({LOCK_FILE} is held\\)"):
        lock_run_dir(tmp_path)
    first.close()  # what the kernel does when that process ends, killed or not
    lock_run_dir(tmp_path).close()


def test_resume_accepts_the_saved_curriculum_however_it_is_spelled(tmp_path, monkeypatch):
    from pathlib import Path

    root = Path(train_cli.__file__).resolve().parent
    run = tmp_path / "saved"
    run.mkdir()
    cfg = apply_preset("smoke").replace(curriculum=str(root / "mazes" / "cam.curriculum"))
    (run / "config.json").write_text(json.dumps(dict(cfg.to_dict(), run_dir=str(run))))
    monkeypatch.chdir(root / "mazes")
    args = train_cli.build_parser().parse_args(["--resume", str(run), "--curriculum", "cam.curriculum"])
    assert train_cli.resume_config(args)[0].curriculum == cfg.curriculum  # the saved spelling stays
    args = train_cli.build_parser().parse_args(["--resume", str(run), "--curriculum", "shaft.curriculum"])
    with pytest.raises(ConfigError, match="--curriculum shaft.curriculum"):
        train_cli.resume_config(args)


def test_resume_of_a_default_curriculum_run_accepts_that_curriculum_named(tmp_path, monkeypatch):
    """A run that gave no --curriculum saves "" (the default file). A resume naming that file, or a
    copy with the same mazes, goes on; before, "" was compared with the path as text and the
    refusal ended "(saved: )". One naming other mazes is refused with both sides' files and mazes."""
    import re
    from pathlib import Path

    from cdan_jax.env.mazes import DEFAULT_CURRICULUM, MAZES_DIR

    root = Path(train_cli.__file__).resolve().parent
    run = tmp_path / "saved"
    run.mkdir()
    cfg = apply_preset("smoke")
    assert cfg.curriculum == ""
    (run / "config.json").write_text(json.dumps(dict(cfg.to_dict(), run_dir=str(run))))
    monkeypatch.chdir(root)
    copy = tmp_path / "copy.curriculum"  # the seven mazes again, by path from another folder
    names = ["line", "corner1", "corner2", "square1", "square2", "maze1", "maze2"]
    copy.write_text("".join(f"{MAZES_DIR / n}.maze\n" for n in names))
    for given in ("mazes/cam.curriculum", str(DEFAULT_CURRICULUM), str(copy)):
        args = train_cli.build_parser().parse_args(["--resume", str(run), "--curriculum", given])
        assert train_cli.resume_config(args)[0].curriculum == "", given  # the saved value stays
    two = tmp_path / "two.curriculum"
    two.write_text(f"{MAZES_DIR / 'line.maze'}\n{MAZES_DIR / 'corner1.maze'}\n")
    args = train_cli.build_parser().parse_args(["--resume", str(run), "--curriculum", str(two)])
    with pytest.raises(ConfigError) as e:
        train_cli.resume_config(args)
    assert str(e.value).endswith(f"would change it: --curriculum {two} (mazes line,corner1) "
                                 f"(saved: {DEFAULT_CURRICULUM} (mazes {','.join(names)}))")
    # the other way round: a run of two mazes, resumed naming the default file
    (run / "config.json").write_text(json.dumps(dict(cfg.to_dict(), run_dir=str(run), curriculum=str(two))))
    args = train_cli.build_parser().parse_args(["--resume", str(run), "--curriculum", "mazes/cam.curriculum"])
    with pytest.raises(ConfigError, match=re.escape(f"--curriculum mazes/cam.curriculum (mazes {','.join(names)}) "
                                                    f"(saved: {two} (mazes line,corner1))")):
        train_cli.resume_config(args)


def test_a_new_runs_curriculum_is_kept_absolute_and_a_relative_one_resumes_only_where_it_started(tmp_path, monkeypatch):
    """A relative --curriculum was saved as typed, so a resume from another working directory
    failed with "--curriculum: no such file", a flag the user had not given, and no flag could
    fix it. A new run now keeps the absolute path; an older run's relative path is refused in one
    line that says where to resume from."""
    from pathlib import Path

    from cdan_jax.env.mazes import DEFAULT_CURRICULUM
    from cdan_jax.run import table1

    root = Path(train_cli.__file__).resolve().parent
    monkeypatch.chdir(root)
    args = train_cli.build_parser().parse_args(["--preset", "smoke", "--curriculum", "mazes/cam.curriculum"])
    assert train_cli.config_from_args(args)[0].curriculum == str(DEFAULT_CURRICULUM)
    assert train_cli.config_from_args(train_cli.build_parser().parse_args(["--preset", "smoke"]))[0].curriculum == ""
    assert table1.resolve("smoke", curriculum="mazes/cam.curriculum").curriculum == str(DEFAULT_CURRICULUM)
    run = tmp_path / "old"
    run.mkdir()
    cfg = apply_preset("smoke")
    (run / "config.json").write_text(json.dumps(dict(cfg.to_dict(), run_dir=str(run), curriculum="mazes/cam.curriculum")))
    assert train_cli.resume_config(train_cli.build_parser().parse_args(["--resume", str(run)]))[0].curriculum == \
        "mazes/cam.curriculum"  # from where it started: goes on as before
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as e:
        train_cli.resume_config(train_cli.build_parser().parse_args(["--resume", str(run)]))
    assert str(e.value) == (f"--resume {run}: the run's curriculum file mazes/cam.curriculum is not there: a path "
                            f"relative to the directory the run started in, not found from {tmp_path}; resume from "
                            "that directory")
    gone = tmp_path / "moved.curriculum"
    (run / "config.json").write_text(json.dumps(dict(cfg.to_dict(), run_dir=str(run), curriculum=str(gone))))
    with pytest.raises(ConfigError) as e:
        train_cli.resume_config(train_cli.build_parser().parse_args(["--resume", str(run)]))
    assert str(e.value) == f"--resume {run}: the run's curriculum file {gone} is not there"


def test_a_seeds_evaluation_keys_do_not_depend_on_the_run_it_is_in():
    """Trainer.seed_keys: seed s gets the same keys alone and at any place in a vmapped run, and a
    one-seed run keeps the key it had before (the run's key split over a seed axis of 1)."""
    from types import SimpleNamespace

    from cdan_jax.algo.trainer import Trainer

    def keys(seeds, tag):
        return np.asarray(Trainer.seed_keys(SimpleNamespace(config=SimpleNamespace(seeds=seeds)), 10_000, tag))

    together = keys((2, 0, 1), 3)
    assert together.shape == (3, 2)
    for i, s in enumerate((2, 0, 1)):
        np.testing.assert_array_equal(together[i], keys((s,), 3)[0])
        old = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(10_000 + s), 3), 1)[0]
        np.testing.assert_array_equal(keys((s,), 3)[0], np.asarray(old))
    assert not np.array_equal(keys((0,), 3), keys((0,), 4))  # each stage (tag) its own draws


def test_a_checkpoint_of_another_state_layout_is_refused_and_kept(tmp_path):
    """A resume with a trainer whose state has other arrays than the saved one (another version
    of the code) is refused in one line naming the first difference; the checkpoints stay where
    they are. Before, orbax's mismatch read as a corrupt file: every checkpoint was moved to
    checkpoints.corrupt/ and the run started over from scratch."""
    import jax.numpy as jnp

    from cdan_jax.run.checkpoints import CheckpointLayoutError, Checkpoints

    ckpt = Checkpoints(tmp_path / "checkpoints")
    state = {"a": jnp.ones((2, 3)), "b": jnp.zeros(4, jnp.int32), "c": jnp.arange(5.0)}
    progress = {"stage": 0, "stage_iteration": 1, "iteration": 1, "evals": []}
    ckpt.save(state, progress)
    ckpt.save(state, dict(progress, stage_iteration=2, iteration=2))
    with pytest.raises(CheckpointLayoutError, match=r"3 saved arrays, 2 in this trainer's state"):
        ckpt.restore_newest_good({"a": state["a"], "c": state["c"]}, log=lambda s: None)
    with pytest.raises(CheckpointLayoutError) as e:
        ckpt.restore_newest_good(dict(state, c=jnp.arange(6.0)), log=lambda s: None)
    assert str(e.value).startswith(f"checkpoint {ckpt.path(1)} holds a training state of another layout "
                                   "(array leaf_00002, ['c']: saved [5] float32, this trainer's [6] float32)")
    assert isinstance(e.value, ConfigError)  # train.py: "error: ..." and exit status 2
    assert ckpt.steps() == [0, 1] and not (tmp_path / "checkpoints.corrupt").exists()
    restored, prog, step = ckpt.restore_newest_good(state, log=lambda s: None)
    assert step == 1 and prog["iteration"] == 2
    np.testing.assert_array_equal(restored["c"], np.arange(5.0))
    ckpt.close()


def test_overwrite_replaces_only_an_idle_run_directory(tmp_path):
    """--overwrite empties a run's directory, and nothing else: a directory of other files (a
    mistyped --run-dir), a symbolic link, or a run another process holds the lock of. Before, each
    was deleted whole, the last under the running process."""
    from cdan_jax.run.directory import LOCK_FILE, lock_run_dir, prepare_run_dir

    home = tmp_path / "home"
    (home / "docs").mkdir(parents=True)
    (home / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"holds files but is not a run directory \(no config.json\)"):
        prepare_run_dir(home, overwrite=True, resume=False)
    assert (home / "notes.txt").read_text() == "mine" and (home / "docs").is_dir()

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "metrics.jsonl").write_text("row\n")
    link = tmp_path / "link"
    link.symlink_to(run)
    with pytest.raises(ConfigError, match="is a symbolic link"):
        prepare_run_dir(link, overwrite=True, resume=False)
    busy = lock_run_dir(run)  # another process training here
    with pytest.raises(ConfigError, match=f"is in use by another training process \\({LOCK_FILE} is held\\)"):
        prepare_run_dir(run, overwrite=True, resume=False)
    assert (run / "metrics.jsonl").read_text() == "row\n"
    busy.close()
    prepare_run_dir(run, overwrite=True, resume=False)  # idle: emptied and made again
    assert run.is_dir() and not any(run.iterdir())


def test_a_resume_drops_the_outputs_written_after_its_checkpoint(tmp_path):
    """A resume from an older checkpoint than the newest outputs (the newest checkpoint corrupt,
    or none left): the evaluation and results files of the abandoned attempt go, as its
    metrics.jsonl rows do; the stages the checkpoint has done keep theirs."""
    from cdan_jax.run.loop import _drop_outputs_after

    (tmp_path / "eval").mkdir()
    for name in ("stage_1.npz", "stage_2.npz", "stage_3.npz", "diversity.npz"):
        (tmp_path / "eval" / name).write_bytes(b"x")
    for ext in ("json", "csv", "md"):
        (tmp_path / f"results.{ext}").write_text(json.dumps({"stages_done": 3}) if ext == "json" else "r")
    assert _drop_outputs_after(tmp_path, 3, 3) == []  # a finished run: all stand
    assert _drop_outputs_after(tmp_path, 1, 3) == ["eval/stage_2.npz", "eval/stage_3.npz", "eval/diversity.npz",
                                                   "results.json", "results.csv", "results.md"]
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["stage_1.npz"]
    assert _drop_outputs_after(tmp_path, 0, 3) == ["eval/stage_1.npz"]  # from scratch



# ------------------------------------------------- resumes of a run directory, in process, no compile
def _two_maze_config(tmp_path, run):
    """The fault tests' shrunk smoke run (two mazes, 3 iterations per stage), no diversity rollout."""
    from cdan_jax.env.mazes import MAZES_DIR

    cur = tmp_path / "two.curriculum"
    cur.write_text(f"{MAZES_DIR / 'line.maze'}\n{MAZES_DIR / 'corner1.maze'}\n")
    return apply_preset("smoke").replace(curriculum=str(cur), num_envs=8, unroll_length=10, num_minibatches=2,
                                         stage_steps=240, hidden_sizes=(16,), seeds=(3,), diversity_episodes=0,
                                         run_dir=str(run)).validate()


def _finished_run(tmp_path, *, metrics_rows: int | None = 6, layout: str = "trainer", layouts=None, **trained_with):
    """A run directory as a finished run leaves it, without training: config.json (compact, as no
    version of train.py writes it: a rewrite shows), environment.jsonl, `metrics_rows` rows of
    metrics.jsonl (None: no file) and one checkpoint after the last stage. Its state is the trainer's layout in
    zeros (``layout="other"``: two arrays of another trainer), and its record of what was trained
    is the config with `trained_with` changed, and with `layouts` (the mazes' texts) where given: a
    checkpoint from before that record has none. Returns (config, run directory)."""
    import jax.numpy as jnp

    from cdan_jax.algo.trainer import Trainer
    from cdan_jax.config import RESUME_MAY_CHANGE
    from cdan_jax.run.checkpoints import Checkpoints

    run = tmp_path / "run"
    run.mkdir()
    cfg = _two_maze_config(tmp_path, run)
    (run / "config.json").write_text(json.dumps(cfg.to_dict()))
    runfiles.append_environment(run, "fresh")
    if metrics_rows is not None:
        (run / "metrics.jsonl").write_text("".join(json.dumps({"iteration": g}) + "\n"
                                                   for g in range(1, metrics_rows + 1)))
    trainer = Trainer(cfg)
    state = (jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(trainer.init))
             if layout == "trainer" else {"a": jnp.ones(3), "b": jnp.zeros(2)})
    trained = {k: v for k, v in cfg.to_dict().items() if k not in RESUME_MAY_CHANGE + ("run_dir",)}
    meta = json.loads(json.dumps({"config": dict(trained, **trained_with), "mazes": ["line", "corner1"],
                                  **({} if layouts is None else {"layouts": layouts})}))
    rng = np.random.default_rng(0)
    evals = [{k: rng.uniform(0, 1, (1, 2)).astype(np.float32).tolist() for k in STAGE_RESULT_KEYS + SAMPLED_RESULT_KEYS}
             for _ in range(2)]
    ckpt = Checkpoints(run / "checkpoints", meta=meta)
    ckpt.save(state, {"stage": 2, "stage_iteration": 0, "iteration": 6, "evals": evals})
    ckpt.close()
    write_results(run, ["line", "corner1"], restore_evals(evals), cfg)
    return cfg, run


@pytest.mark.parametrize("refusal", ["layout", "edited"])
def test_a_refused_resume_leaves_config_json_and_environment_jsonl_as_they_were(tmp_path, refusal):
    """A resume refused at its checkpoint (another state layout; a config edited since it was
    trained) did not run: environment.jsonl, the log of the run's starts, gains no line, and
    config.json is not rewritten. Before, both were written before the checks."""
    from cdan_jax.run.checkpoints import CheckpointLayoutError
    from cdan_jax.run.loop import run_training

    if refusal == "layout":
        cfg, run = _finished_run(tmp_path, layout="other")
        expected, match = CheckpointLayoutError, r"holds a training state of another layout \(2 saved arrays, \d+ in"
    else:
        cfg, run = _finished_run(tmp_path, learning_rate=0.0123)
        expected, match = ConfigError, rf"was trained with another config .*\(learning_rate 0.0123 -> {cfg.learning_rate!r}\)"
    before = {f: (run / f).read_bytes() for f in ("config.json", "environment.jsonl", "metrics.jsonl")}
    assert before["environment.jsonl"].count(b"\n") == 1
    lines = []
    with pytest.raises(expected, match=match):
        run_training(cfg, run, resume=True, log=lines.append)
    assert {f: (run / f).read_bytes() for f in before} == before
    assert not any("resumed" in ln for ln in lines), lines


def test_a_resume_of_results_without_checkpoints_is_refused_and_keeps_them(tmp_path):
    """A merged run (`table1 --merge-seeds` copies no checkpoints) or one copied without them:
    a resume found no checkpoint, started from scratch and removed the results and evaluations
    as outputs of "a later point" than the checkpoint. Refused now, with every file as it was."""
    import shutil

    from cdan_jax.run.loop import run_training

    cfg, run = _finished_run(tmp_path)
    shutil.rmtree(run / "checkpoints")
    (run / "results.json").write_text('{"stages_done": 2}')
    (run / "eval").mkdir()
    (run / "eval" / "stage_1.npz").write_bytes(b"evals")
    before = {f: (run / f).read_bytes() for f in ("config.json", "environment.jsonl", "metrics.jsonl",
                                                   "results.json", "eval/stage_1.npz")}
    with pytest.raises(ConfigError, match=r"holds results but no checkpoint to resume from \(a merged run"):
        run_training(cfg, run, resume=True, log=lambda s: None)
    assert {f: (run / f).read_bytes() for f in before} == before


def test_a_resume_after_a_maze_file_was_edited_in_place_is_refused(tmp_path):
    """Each checkpoint records the mazes' layouts beside their names: a maze file edited since,
    under the same name, is refused naming the maze (the record of names alone let it pass); the
    same layouts go on, and so does a checkpoint from before the record (names only, the test
    above)."""
    from cdan_jax.env.mazes import MAZES_DIR, load_maze
    from cdan_jax.run.loop import run_training

    texts = [load_maze(MAZES_DIR / f"{n}.maze").to_text() for n in ("line", "corner1")]
    cfg, run = _finished_run(tmp_path, layouts=texts)
    assert run_training(cfg, run, resume=True, log=lambda s: None) is not None
    edited = tmp_path / "edited"
    edited.mkdir()
    grown = texts[1] + "#" * len(texts[1].splitlines()[0]) + "\n"  # corner1 trained with one more wall row
    cfg, run = _finished_run(edited, layouts=[texts[0], grown])
    with pytest.raises(ConfigError, match=r"another config or curriculum .*\(maze corner1's layout\)"):
        run_training(cfg, run, resume=True, log=lambda s: None)


def test_a_resume_that_goes_on_appends_its_start(tmp_path):
    """The control of the refusals' test: a resume whose checkpoint passes its checks appends its
    line to environment.jsonl and rewrites config.json (train.py's own format)."""
    from cdan_jax.run.loop import run_training

    cfg, run = _finished_run(tmp_path)
    lines = []
    assert run_training(cfg, run, resume=True, log=lines.append) is not None
    assert any("all 2 stages are done; nothing to train" in ln for ln in lines), lines
    assert not any(ln.startswith("warning:") for ln in lines), lines  # metrics.jsonl has all 6 rows
    starts = [json.loads(x)["start"] for x in (run / "environment.jsonl").read_text().splitlines()]
    assert starts == ["fresh", "resume"]
    assert (run / "config.json").read_text() == cfg.to_json() + "\n"


def test_a_resume_names_the_metrics_rows_the_log_lacks(tmp_path):
    """metrics.jsonl deleted, or without some of the iterations the checkpoint has trained: the
    resume goes on (the checkpoints are the run) but says so in one line; a whole log says nothing."""
    from cdan_jax.run.loop import _metrics_gap, _truncate_metrics

    path = tmp_path / "metrics.jsonl"
    assert _metrics_gap(path, 0) is None  # nothing trained yet: nothing missing
    assert _metrics_gap(path, 6) == ("warning: metrics.jsonl is missing: iterations 1-6 of this run are not in it "
                                     "(its checkpoint has trained 6); the run goes on from the checkpoint without them")

    def gap(iterations, trained):
        rows = "".join(json.dumps({"iteration": g, "loss": 0.5}) + "\n" for g in iterations)
        path.write_text(rows + "{half a row\n" + json.dumps({"iteration": trained + 1}) + "\n")
        dropped, kept = _truncate_metrics(path, trained)  # the resume's order: truncate, then the gap
        assert dropped == 2 and path.read_text() == rows and kept == set(iterations)
        line = _metrics_gap(path, trained, kept)  # the kept iterations, not a second read
        assert _metrics_gap(path, trained) == line  # the same line from the file itself
        return line

    assert gap(range(1, 7), 6) is None
    assert gap([1, 2, 3], 6) == ("warning: metrics.jsonl lacks iterations 4-6 of this run (3 of the 6 its "
                                 "checkpoint has trained); the run goes on from the checkpoint without them")
    assert gap([1, 3, 6], 6).startswith("warning: metrics.jsonl lacks iterations 2, 4-5 of this run (3 of the 6 ")
    assert gap(range(2, 21, 2), 20).startswith("warning: metrics.jsonl lacks iterations 1, 3, 5, 7, ... of this "
                                              "run (10 of the 20 ")


def test_the_compressed_metrics_are_restored_as_the_plain_log_whole_or_not_at_all(tmp_path):
    """`_restore_compressed_metrics` (a resume that trains, of a directory as committed): the .xz or
    .gz text becomes metrics.jsonl and the compressed file stays; nothing is done beside a plain log
    or without any. A stream cut short or corrupted is not restored: a corrupted deflate stream
    decodes to garbled rows before its error shows (checked here), which a restore would persist."""
    import gzip
    import io
    import lzma
    import zlib

    from cdan_jax.run.loop import _restore_compressed_metrics

    text = "".join(json.dumps({"iteration": g, "x": "y" * 40}) + "\n" for g in range(1, 301))
    assert _restore_compressed_metrics(tmp_path) is None and not (tmp_path / "metrics.jsonl").exists()
    for suffix, packed in ((".xz", lzma.compress(text.encode())), (".gz", gzip.compress(text.encode()))):
        d = tmp_path / suffix[1:]
        d.mkdir()
        (d / f"metrics.jsonl{suffix}").write_bytes(packed)
        assert _restore_compressed_metrics(d) == (
            f"metrics.jsonl: restored from metrics.jsonl{suffix} (this resume appends to it; metrics.jsonl{suffix} "
            "is left as it was: compress metrics.jsonl again to commit the run)")
        assert (d / "metrics.jsonl").read_text() == text and (d / f"metrics.jsonl{suffix}").read_bytes() == packed
        (d / "metrics.jsonl").write_text("kept\n")
        assert _restore_compressed_metrics(d) is None and (d / "metrics.jsonl").read_text() == "kept\n"
    corrupt = bytearray(gzip.compress(text.encode(), compresslevel=1))
    corrupt[len(corrupt) // 2: len(corrupt) // 2 + 64] = bytes(64)  # zeros in the middle of the deflate stream
    lenient = []
    with gzip.open(io.BytesIO(bytes(corrupt)), "rt") as fh:
        try:
            lenient.extend(fh)
        except (EOFError, zlib.error):
            pass
    assert "".join(lenient) != text and not text.startswith("".join(lenient))  # garbled, not a prefix
    for name, packed in (("corrupt.gz", bytes(corrupt)), ("cut.xz", lzma.compress(text.encode())[:-40])):
        d = tmp_path / name
        d.mkdir()
        suffix = name[name.index("."):]
        (d / f"metrics.jsonl{suffix}").write_bytes(packed)
        line = _restore_compressed_metrics(d)
        assert line.startswith(f"warning: metrics.jsonl{suffix} is cut short or corrupt (") and line.endswith(
            f"not restored; this resume starts a new metrics.jsonl without the earlier rows (metrics.jsonl{suffix} "
            "is left as it was)"), line
        assert not (d / "metrics.jsonl").exists() and (d / f"metrics.jsonl{suffix}").read_bytes() == packed


@pytest.mark.parametrize("suffix", [".xz", ".gz"])
def test_a_finished_runs_resume_reads_its_compressed_metrics_where_they_are(tmp_path, suffix):
    """A finished run that keeps its log compressed (committed): its resume trains nothing, writes no
    plain copy, and finds every row in the compressed file (no warning). Before, it warned that the
    log was missing."""
    import gzip
    import lzma

    from cdan_jax.run.loop import run_training

    cfg, run = _finished_run(tmp_path, metrics_rows=6)
    text = (run / "metrics.jsonl").read_text()
    (run / f"metrics.jsonl{suffix}").write_bytes((lzma if suffix == ".xz" else gzip).compress(text.encode()))
    (run / "metrics.jsonl").unlink()
    lines = []
    assert run_training(cfg, run, resume=True, log=lines.append) is not None
    assert any("all 2 stages are done; nothing to train" in ln for ln in lines), lines
    assert not [ln for ln in lines if "restored from" in ln or ln.startswith("warning: metrics.jsonl")], lines
    assert not (run / "metrics.jsonl").exists()
    # with rows missing from the compressed log, the warning names that file
    (run / f"metrics.jsonl{suffix}").write_bytes((lzma if suffix == ".xz" else gzip).compress(
        "".join(text.splitlines(keepends=True)[:3]).encode()))
    lines = []
    assert run_training(cfg, run, resume=True, log=lines.append) is not None
    assert [ln for ln in lines if ln.startswith("warning: metrics")] == [
        f"warning: metrics.jsonl{suffix} lacks iterations 4-6 of this run (3 of the 6 its checkpoint has trained); "
        "the run goes on from the checkpoint without them"], lines


@pytest.mark.parametrize("rows", [None, 3])
def test_a_resume_without_its_metrics_rows_warns_and_goes_on(tmp_path, rows):
    """run_training's resume logs `_metrics_gap`'s line, and goes on (here: a finished run,
    nothing to train). Before, a deleted metrics.jsonl was recreated without a word."""
    from cdan_jax.run.loop import run_training

    cfg, run = _finished_run(tmp_path, metrics_rows=rows)
    lines = []
    assert run_training(cfg, run, resume=True, log=lines.append) is not None
    warned = [ln for ln in lines if ln.startswith("warning: metrics.jsonl")]
    if rows is None:
        assert warned == ["warning: metrics.jsonl is missing: iterations 1-6 of this run are not in it (its checkpoint "
                          "has trained 6); the run goes on from the checkpoint without them"], lines
    else:
        assert warned == ["warning: metrics.jsonl lacks iterations 4-6 of this run (3 of the 6 its checkpoint has "
                          "trained); the run goes on from the checkpoint without them"], lines
    assert any("all 2 stages are done; nothing to train" in ln for ln in lines), lines
    assert [json.loads(x)["start"] for x in (run / "environment.jsonl").read_text().splitlines()] == ["fresh", "resume"]
