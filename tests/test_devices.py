"""The startup device line and the CUDA-jax hint: no compiles."""

from __future__ import annotations

import re
from pathlib import Path

import jax
import pytest

from cdan_jax import devices


def test_device_line_names_backend_and_devices_on_this_machine():
    line = devices.describe_backend()
    assert re.fullmatch(r"[a-z]+: \d+ x [^,]+(, \d+ x [^,]+)*", line), line
    assert line.startswith(jax.default_backend() + ": ")
    counts = [int(n) for n in re.findall(r"(\d+) x ", line)]
    assert sum(counts) == jax.device_count()
    if jax.default_backend() == "cpu":
        assert line == f"cpu: {jax.device_count()} x cpu"


def test_device_line_format():
    assert devices.describe_devices("gpu", ["NVIDIA H100 80GB HBM3"]) == "gpu: 1 x NVIDIA H100 80GB HBM3"
    assert devices.describe_devices("gpu", ["H100"] * 4) == "gpu: 4 x H100"
    assert devices.describe_devices("gpu", ["A", "B", "A"]) == "gpu: 2 x A, 1 x B"


@pytest.mark.parametrize("smi, proc, present", [
    ("/usr/bin/nvidia-smi", False, True),
    (None, True, True),
    (None, False, False),
])
def test_driver_detection_is_injectable(smi, proc, present):
    seen = []

    def exists(path):
        seen.append(path)
        return proc

    assert devices.nvidia_driver_present(which=lambda name: smi, exists=exists) is present
    assert all(p == devices.NVIDIA_PROC_VERSION for p in seen)


def test_fallback_hint_on_cpu_with_a_driver():
    hint = devices.cuda_fallback_hint("cpu", driver_present=True)
    assert hint is not None and "\n" not in hint
    assert "pip install -e '.[cuda]'" in hint and "jax[cuda12]" in hint


def test_no_hint_without_a_driver_or_off_the_cpu():
    assert devices.cuda_fallback_hint("cpu", driver_present=False) is None
    assert devices.cuda_fallback_hint("gpu", driver_present=True) is None


def test_default_hint_uses_the_real_detection(monkeypatch):
    monkeypatch.setattr(devices, "nvidia_driver_present", lambda: True)
    assert devices.cuda_fallback_hint("cpu") == devices.CUDA_INSTALL_HINT
    monkeypatch.setattr(devices, "nvidia_driver_present", lambda: False)
    assert devices.cuda_fallback_hint("cpu") is None


def test_train_py_prints_the_device_line_first(monkeypatch, capsys):
    """A refused setting stops train.py before anything compiles, after the device line."""
    monkeypatch.setattr(devices, "nvidia_driver_present", lambda: True)
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    import train

    assert train.main(["--preset", "smoke", "--num-envs", "0"]) == 2
    out = capsys.readouterr().out.splitlines()
    assert out[0] == devices.describe_backend()
    if jax.default_backend() == "cpu":
        assert out[1] == devices.CUDA_INSTALL_HINT
