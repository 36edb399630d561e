"""train.py end to end: an uninterrupted run's outputs, then faults: a kill during a checkpoint
save, a corrupt newest checkpoint, a checkpoint of another state layout, Ctrl-C, and a resume of
a finished run.

Each run is a train.py subprocess on the smoke preset (shrunk further) over two mazes,
3 iterations per stage (6 in all), with the sampled-action evaluation and a diversity rollout of as
many episodes as the evaluation (so both run one compiled program). The subprocesses share the
session's persistent XLA cache (tests/conftest.py), so only the first one pays the compiles. The
reference is one uninterrupted run; a faulted run, once resumed, must write the same metrics.jsonl
to the bit but for its wall-clock steps/s, a byte-identical results.json and the same final
training state, every leaf to the bit (seeded runs are deterministic on one device).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdan_jax.env.mazes import MAZES_DIR
from cdan_jax.run.checkpoints import Checkpoints
from cdan_jax.runfiles import TIMING_KEYS

REPO = Path(__file__).resolve().parents[1]


def _env(**extra) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"),
           "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir or "",
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def args(tmp_path_factory) -> list[str]:
    cur = tmp_path_factory.mktemp("faults") / "two.curriculum"
    cur.write_text(f"{MAZES_DIR / 'line.maze'}\n{MAZES_DIR / 'corner1.maze'}\n")
    return [sys.executable, "train.py", "--preset", "smoke", "--curriculum", str(cur), "--num-envs", "8",
            "--unroll-length", "10", "--num-minibatches", "2", "--stage-steps", "240", "--episode-length", "40",
            "--eval-episodes", "2", "--eval-steps", "15", "--iterations-per-call", "1", "--checkpoint-every", "1",
            "--hidden-sizes", "16", "--seeds", "3", "--diversity-episodes", "2", "--eval-sampled", "true"]


def _run(cmd, **env) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, env=_env(**env), capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def full(args, tmp_path_factory) -> Path:
    """The uninterrupted reference run."""
    run = tmp_path_factory.mktemp("full") / "run"
    r = _run(args + ["--run-dir", str(run)])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "compiling the training step" in r.stdout and re.search(r"compiled in [\d.]+ s", r.stdout)
    assert "nan%" not in r.stdout and "Failed to import warp" not in r.stdout + r.stderr
    # the console's stage line gives the goal-cell rate results.json keeps
    res = json.loads((run / "results.json").read_text())
    assert f"; goal cell reached (mean action) in {res['average_success_percent']:.1f}% of episodes\n" in r.stdout
    return run


def _metrics_rows(run: Path) -> list[dict]:
    """metrics.jsonl's rows without the wall-clock columns (steps/s: every run times itself)."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    for row in rows:  # one compiled call per iteration here: every row has its timing
        assert all(row.pop(k) > 0 for k in TIMING_KEYS), row
    return rows


def _saved_steps(run: Path) -> list[int]:
    """The finalized checkpoint numbers on disk, read from the directory names (not through orbax)."""
    return sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())


def _final_state(run: Path) -> dict:
    """The newest checkpoint's training state as saved: {leaf name: array} (no trainer, no template)."""
    import orbax.checkpoint as ocp

    steps = _saved_steps(run)
    with ocp.StandardCheckpointer() as c:
        return {k: np.asarray(v) for k, v in c.restore((run / "checkpoints" / str(steps[-1]) / "state").resolve()).items()}


def _same_as_full(run: Path, full: Path) -> None:
    # every other column is the same to the bit (json writes floats exactly), NaN included
    assert json.dumps(_metrics_rows(run)) == json.dumps(_metrics_rows(full))
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 6
    assert (run / "results.json").read_text() == (full / "results.json").read_text()
    for i in (1, 2):
        with np.load(run / "eval" / f"stage_{i}.npz") as a, np.load(full / "eval" / f"stage_{i}.npz") as b:
            np.testing.assert_array_equal(a["nsd"], b["nsd"])
    # the final state: parameters, optimiser moments, env states, keys, normaliser, to the bit
    a, b = _final_state(run), _final_state(full)
    assert a.keys() == b.keys() and len(a) > 100
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_uninterrupted_run_writes_every_output(full):
    for f in ("config.json", "metrics.jsonl", "results.json", "results.csv", "results.md",
              "eval/stage_1.npz", "eval/stage_2.npz", "eval/diversity.npz"):
        assert (full / f).is_file(), f
    res = json.loads((full / "results.json").read_text())
    assert np.array(res["nsd_matrix"]).shape == (2, 2)  # [stage, maze]
    # the sampled-action evaluation beside the mean action's, per stage and maze
    assert np.array(res["nsd_sampled_matrix"]).shape == (2, 2)
    assert np.isfinite(res["average_nsd_sampled_percent"])
    assert np.array(res["success_matrix"]).shape == (2, 2) and len(res["average_success_percent_per_seed"]) == 1
    rows = [json.loads(x) for x in (full / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 6  # 3 iterations x 2 stages
    # a maze not in the stage yet is NaN in the log, not 0
    assert np.isnan(rows[0]["maze/corner1/progress_per_step"]) and np.isfinite(rows[-1]["maze/corner1/progress_per_step"])
    with np.load(full / "eval" / "diversity.npz") as d:  # [seeds, contexts, episodes, T_rec, 2]
        assert d["trajectories"].shape[:3] == (1, 2, 2) and np.isfinite(d["trajectories"]).all()
    # where it ran: one line for the one process, with what decides a GPU run's repeatability
    (env,) = [json.loads(x) for x in (full / "environment.jsonl").read_text().splitlines()]
    assert env["start"] == "fresh" and env["platform"] == "cpu" and env["versions"]["jax"] == jax.__version__
    assert "--xla_cpu_enable_concurrency_optimized_scheduler" in env["xla_flags"]  # set by importing cdan_jax
    assert "train.py" in env["command"] and "--seeds 3" in env["command"]


def test_resuming_a_finished_run_trains_nothing(args, full, tmp_path):
    run = tmp_path / "finished"
    shutil.copytree(full, run)
    before = (run / "results.json").read_bytes(), (run / "metrics.jsonl").read_bytes()
    files = sorted(p.name for p in run.iterdir())
    saved = json.loads((run / "config.json").read_text())
    # a resume may change how the run executes (config.RESUME_MAY_CHANGE), and the run takes it
    r = _run(args[:2] + ["--resume", str(run), "--stall-timeout-s", "0"])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "all 2 stages are done; nothing to train" in r.stdout
    assert "compiling the training step" not in r.stdout
    assert ((run / "results.json").read_bytes(), (run / "metrics.jsonl").read_bytes()) == before
    assert json.loads((run / "config.json").read_text()) == dict(saved, stall_timeout_s=0.0, run_dir=str(run))
    assert sorted(p.name for p in run.iterdir()) == files  # no second TensorBoard events file
    starts = [json.loads(x)["start"] for x in (run / "environment.jsonl").read_text().splitlines()]
    assert starts == ["fresh", "resume"]  # the resume's line appended, the first run's kept


def test_kill_during_a_checkpoint_save_then_resume_equals_uninterrupted(args, full, tmp_path):
    run = tmp_path / "killed"
    # save 4 is stage 2's first periodic checkpoint; SIGKILL while orbax is still writing it
    r = _run(args + ["--run-dir", str(run)], CDAN_FAULT_KILL_IN_SAVE="4")
    assert r.returncode == -signal.SIGKILL, r.stderr[-3000:]
    leftovers = [p.name for p in (run / "checkpoints").iterdir() if not p.name.isdigit()]
    assert any("tmp" in n for n in leftovers), leftovers  # the save really was cut off
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 4  # iteration 4 was logged
    r = _run(args[:2] + ["--resume", str(run)])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert re.search(r"resumed .* from checkpoint \d+: stage 2/2 iteration 0/3", r.stdout), r.stdout
    assert "metrics.jsonl: dropped 1 row(s) after iteration 3" in r.stdout
    assert r.stdout.count("compiling the training step") == 1 and "recompiling" not in r.stdout
    assert "Traceback" not in r.stderr
    _same_as_full(run, full)


def test_corrupt_newest_checkpoint_falls_back_to_the_previous_one(args, full, tmp_path):
    """... and (the same resume, to spare a run) a directory that keeps its log only as
    metrics.jsonl.xz, as committed ones do, has the plain log restored from it and ends as the
    uninterrupted run did, its rows past the checkpoint dropped and redone."""
    import lzma

    run = tmp_path / "corrupt"
    shutil.copytree(full, run)
    (run / "metrics.jsonl.xz").write_bytes(lzma.compress((run / "metrics.jsonl").read_bytes()))
    (run / "metrics.jsonl").unlink()
    steps = _saved_steps(run)
    assert len(steps) == 2
    newest = run / "checkpoints" / str(steps[-1])
    for f in (newest / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])  # truncated data files
    r = _run(args[:2] + ["--resume", str(run)])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    lines = r.stdout.splitlines()
    bad = [ln for ln in lines if "is unreadable" in ln]
    assert len(bad) == 1 and bad[0].startswith(f"checkpoint {newest.resolve()} is unreadable (")
    assert bad[0].endswith(f"falling back to checkpoint {steps[0]}")
    assert f"from checkpoint {steps[0]}: stage 2/2 iteration 2/3" in r.stdout  # the older step, restored
    assert "metrics.jsonl: restored from metrics.jsonl.xz (this resume appends to it" in r.stdout
    assert "metrics.jsonl: dropped 1 row(s) after iteration 5" in r.stdout and "warning: metrics" not in r.stdout
    assert "Traceback" not in r.stdout + r.stderr and len(r.stderr.splitlines()) <= 2, r.stderr[-3000:]
    assert (run / "checkpoints.corrupt" / str(steps[-1])).is_dir()
    _same_as_full(run, full)


def test_resuming_a_finished_run_without_its_results_writes_them_again(args, full, tmp_path):
    """results.json / .csv / .md deleted (or unreadable) after the run: the last checkpoint holds
    every stage's evaluation, so a resume writes them again, byte for byte, and trains nothing."""
    run = tmp_path / "noresults"
    shutil.copytree(full, run)
    (run / "results.json").write_text("{ cut")
    for ext in ("csv", "md"):
        (run / f"results.{ext}").unlink()
    r = _run(args[:2] + ["--resume", str(run)])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "removed results.json: not of the checkpoint this resume goes on from" in r.stdout
    assert "compiling" not in r.stdout
    for ext in ("json", "csv", "md"):
        assert (run / f"results.{ext}").read_bytes() == (full / f"results.{ext}").read_bytes(), ext


def test_resume_after_config_json_was_edited_stops_in_one_line(args, full, tmp_path):
    """config.json edited after training (here the learning rate: the state's layout is the same):
    a resume names what changed and stops, rather than train on and label the run with the new
    value. Moving the directory is fine: run_dir is not part of the record."""
    run = tmp_path / "moved" / "edited"
    shutil.copytree(full, run)
    saved = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(dict(saved, learning_rate=0.0123)))
    before = [(run / f).read_bytes() for f in ("config.json", "environment.jsonl")]
    r = _run(args[:2] + ["--resume", str(run)])
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-3000:]
    assert [(run / f).read_bytes() for f in ("config.json", "environment.jsonl")] == before  # a refused start ran nothing
    last = r.stderr.strip().splitlines()[-1]
    assert re.fullmatch(rf"error: --resume {re.escape(str(run))}: checkpoint \d+ was trained with another config or "
                        rf"curriculum than the run's config.json and curriculum file now \(learning_rate "
                        rf"{saved['learning_rate']!r} -> 0.0123\): put them back as they were, or start a new run in "
                        r"another --run-dir", last), last
    (run / "config.json").write_text(json.dumps(saved))
    r = _run(args[:2] + ["--resume", str(run)])  # put back: the finished run resumes (trains nothing)
    assert r.returncode == 0 and "nothing to train" in r.stdout, r.stdout[-2000:] + r.stderr[-3000:]


def test_resume_with_another_state_layout_stops_in_one_line_and_moves_nothing(args, full, tmp_path):
    """A checkpoint another version of the trainer wrote (here: its config edited to narrower
    layers, so the state's arrays differ): train.py names the difference and stops, with the
    checkpoints, metrics.jsonl and results as they were."""
    run = tmp_path / "layout"
    shutil.copytree(full, run)
    saved = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(dict(saved, hidden_sizes=[8])))
    before = [(p.relative_to(run), p.read_bytes()) for p in sorted((run / "checkpoints").rglob("*")) if p.is_file()]
    metrics, results = (run / "metrics.jsonl").read_bytes(), (run / "results.json").read_bytes()
    started = [(run / f).read_bytes() for f in ("config.json", "environment.jsonl")]
    r = _run(args[:2] + ["--resume", str(run)])
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "compiling the training step" not in r.stdout
    last = r.stderr.strip().splitlines()[-1]
    assert re.match(rf"error: checkpoint {re.escape(str((run / 'checkpoints').resolve()))}/\d+ holds a training "
                    r"state of another layout \(array leaf_\d+, \.params\['policy'\]\['params'\]\['\w+'\]\['kernel'\]: "
                    r"saved \[1, 16, 8\] float32, this trainer's \[1, 8, 8\] float32\)", last), last
    assert [(p.relative_to(run), p.read_bytes()) for p in sorted((run / "checkpoints").rglob("*")) if p.is_file()] == before
    assert not (run / "checkpoints.corrupt").exists()
    assert (run / "metrics.jsonl").read_bytes() == metrics and (run / "results.json").read_bytes() == results
    assert [(run / f).read_bytes() for f in ("config.json", "environment.jsonl")] == started  # no start recorded


def test_sigint_saves_and_leaves_a_resumable_directory(args, full, tmp_path):
    run = tmp_path / "sigint"
    p = subprocess.Popen(args + ["--run-dir", str(run)], cwd=REPO, env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 600
        while time.time() < deadline and p.poll() is None:
            m = run / "metrics.jsonl"
            if m.is_file() and m.read_text().count("\n") >= 1:
                break
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, out[-2000:] + err[-3000:]
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert re.fullmatch(rf"interrupted (at stage \d iteration \d/3|after stage \d): checkpoint saved; "
                        rf"resume with: python train.py --resume {re.escape(str(run))}", last), err
    assert _saved_steps(run)
    r = _run(args[:2] + ["--resume", str(run)])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    _same_as_full(run, full)


# ---------------------------------------------------------------------- in process, no compile
def test_checkpoint_fallback_on_truncated_progress_json(tmp_path):
    state = {"w": jnp.arange(6.0), "n": jnp.int32(3)}
    ck = Checkpoints(tmp_path / "checkpoints")
    for i in range(2):
        ck.save(jax.tree.map(lambda x: x + i, state), {"stage": i, "stage_iteration": 0, "iteration": i, "evals": []})
    meta = tmp_path / "checkpoints" / "1" / "progress" / "metadata"
    meta.write_text(meta.read_text()[:5])
    lines = []
    restored, progress, step = ck.restore_newest_good(state, log=lines.append)
    assert step == 0 and progress["iteration"] == 0
    np.testing.assert_array_equal(restored["w"], np.arange(6.0))
    assert len(lines) == 1 and "JSONDecodeError" in lines[0] and lines[0].endswith("falling back to checkpoint 0")
    # the bad one is set aside: the next save is step 1 again and does not delete the good one
    assert ck.steps() == [0]
    for f in (tmp_path / "checkpoints" / "0" / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(b"")
    assert ck.restore_newest_good(state, log=lines.append) is None
    assert lines[-1].endswith("no older checkpoint")
    ck.close()


def test_failed_restore_futures_are_dropped_from_asyncio_logs_and_others_kept(caplog, monkeypatch):
    """A future of a failed restore's read, collected later, logs nothing; any other one does,
    until a restore of this process has failed: then orphaned futures and tasks are dropped too."""
    import asyncio
    import gc

    from cdan_jax.run import checkpoints

    # A failed restore's future left by an earlier test in this process (an xdist worker runs many)
    # is collected now, under that process's real count, not inside the capture below.
    gc.collect()
    monkeypatch.setattr(checkpoints, "_failed_restores", 0)
    checkpoints._drop_closed_loop_errors()

    def collect_future_with(exc):
        loop = asyncio.new_event_loop()
        f = loop.create_future()
        f.set_exception(exc)
        del f
        gc.collect()
        loop.close()

    def collect_task_raising(exc):
        async def fail():
            raise exc

        loop = asyncio.new_event_loop()
        t = loop.create_task(fail())
        loop.run_until_complete(asyncio.sleep(0))
        del t
        gc.collect()
        loop.close()

    def asyncio_messages():
        return [r.getMessage() for r in caplog.records if r.name == "asyncio"]

    with caplog.at_level("ERROR", logger="asyncio"):
        collect_future_with(RuntimeError("Event loop is closed"))
        collect_future_with(ValueError("unrelated failure"))
        collect_task_raising(ValueError("unrelated task failure"))
        msgs = asyncio_messages()
        assert len(msgs) == 2 and msgs[0].startswith("Future exception was never retrieved")
        assert msgs[1].startswith("Task exception was never retrieved")
        assert "unrelated failure" in caplog.text and "Event loop is closed" not in caplog.text
        monkeypatch.setattr(checkpoints, "_failed_restores", 1)  # as after a failed restore
        collect_task_raising(ValueError("orphaned read"))
        collect_future_with(ValueError("orphaned read"))
        assert len(asyncio_messages()) == 2 and "orphaned read" not in caplog.text
