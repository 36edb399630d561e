"""The XLA:CPU stall's guards (README, "XLA:CPU stalls"): the watchdog that ends a run with no
progress, and the line printed where the stall was seen. No jax program runs here."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from cdan_jax.config import ConfigError, TrainConfig
from cdan_jax.run.loop import STALL_EXIT_CODE, StallWatchdog, cpu_stall_hint, stall_where


def test_watchdog_fires_once_after_the_timeout_without_beats():
    calls = []
    t0 = time.monotonic()
    with StallWatchdog(0.3, lambda: "stage 2 iteration 7", on_stall=calls.append, poll_s=0.02):
        time.sleep(0.8)
    assert len(calls) == 1, calls  # once, though 0.5 s more passed after it fired
    msg = calls[0]
    assert "stage 2 iteration 7" in msg and "--resume" in msg and f"exit code {STALL_EXIT_CODE}" in msg
    assert time.monotonic() - t0 >= 0.3


def test_watchdog_stays_quiet_while_beaten_and_after_close():
    calls = []
    dog = StallWatchdog(0.3, lambda: "x", on_stall=calls.append, poll_s=0.02)
    for _ in range(20):  # 1 s of work in 0.05 s calls
        time.sleep(0.05)
        dog.beat()
    dog.close()
    time.sleep(0.5)  # closed: no watching, however long the gap
    assert calls == []
    off = StallWatchdog(0, lambda: "x", on_stall=calls.append)
    assert off._thread is None
    off.close()


def test_watchdog_default_ends_the_process_with_its_exit_code():
    """The default action writes the message and exits 75 while the main thread is still busy."""
    code = ("import time; from cdan_jax.run.loop import StallWatchdog; "
            "StallWatchdog(0.2, lambda: 'the test', poll_s=0.02); time.sleep(30); print('not reached')")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == STALL_EXIT_CODE and "not reached" not in p.stdout
    assert "no progress for" in p.stderr and "the test" in p.stderr
    assert time.monotonic() - t0 < 25


def test_stall_timeout_config_range():
    assert TrainConfig().stall_timeout_s == 1800.0
    TrainConfig(stall_timeout_s=0).validate()
    with pytest.raises(ConfigError, match="stall-timeout-s"):
        TrainConfig(stall_timeout_s=-1).validate()


def test_cpu_stall_hint_names_the_workaround_only_where_the_stall_was_seen():
    hint = cpu_stall_hint("cpu", 3)
    assert "--merge-seeds" in hint and "3 vmapped seeds" in hint and "stop it" in hint
    assert "after 900 s without progress" in cpu_stall_hint("cpu", 4, 900.0)
    assert cpu_stall_hint("cpu", 2) is None and cpu_stall_hint("cpu", 1) is None
    assert cpu_stall_hint("gpu", 3) is None and cpu_stall_hint("tpu", 8) is None


def test_stall_where_names_the_stage_or_the_diversity_evaluation():
    assert stall_where({"stage": 1, "stage_iteration": 7}, 3, "runs/x") == "stage 2 iteration 7 of runs/x"
    # after the last stage, the loop's progress says stage 3 of 3 done: the diversity evaluation runs
    assert stall_where({"stage": 3, "stage_iteration": 0}, 3, "runs/x") == \
        "the diversity evaluation after stage 3 of runs/x"
