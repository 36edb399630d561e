"""What jax runs on, in one line, and how to get CUDA jax when it fell back to the CPU.

    >>> describe_backend()
    'gpu: 1 x NVIDIA H100 80GB HBM3'          # or 'cpu: 1 x cpu'

`train.py` prints `startup_lines()` before it picks a preset: the device line, and on a CPU
backend of a machine with an NVIDIA driver, the command that installs CUDA jax.
"""

from __future__ import annotations

import collections
import os
import shutil
from typing import Callable, Sequence

NVIDIA_PROC_VERSION = "/proc/driver/nvidia/version"
CUDA_INSTALL_HINT = (
    "jax runs on the CPU although this machine has an NVIDIA driver; install CUDA jax with "
    "pip install -e '.[cuda]'  (or: pip install -U 'jax[cuda12]')"
)


def describe_devices(backend: str, device_kinds: Sequence[str]) -> str:
    """'gpu: 2 x NVIDIA H100 80GB HBM3'; several kinds are listed in order of first appearance."""
    counts = collections.Counter(device_kinds)
    kinds = ", ".join(f"{n} x {kind}" for kind, n in counts.items()) or "no devices"
    return f"{backend}: {kinds}"


def describe_backend() -> str:
    """The default backend and its devices (every process's, in a multi-host run)."""
    import jax

    devices = jax.devices()
    return describe_devices(jax.default_backend(), [getattr(d, "device_kind", d.platform) for d in devices])


def nvidia_driver_present(
    which: Callable[[str], str | None] = shutil.which,
    exists: Callable[[str], bool] = os.path.exists,
) -> bool:
    """True when `nvidia-smi` is on PATH or the kernel driver reports a version."""
    return which("nvidia-smi") is not None or exists(NVIDIA_PROC_VERSION)


def cuda_fallback_hint(backend: str | None = None, driver_present: bool | None = None) -> str | None:
    """The install hint when jax is on the CPU and an NVIDIA driver is there; None otherwise.

    `backend` defaults to `jax.default_backend()`, `driver_present` to `nvidia_driver_present()`.
    """
    if backend is None:
        import jax

        backend = jax.default_backend()
    if backend != "cpu":
        return None
    if driver_present is None:
        driver_present = nvidia_driver_present()
    return CUDA_INSTALL_HINT if driver_present else None


def startup_lines() -> list[str]:
    """What `train.py` prints first: the device line, then the hint if it applies."""
    import jax

    lines = [describe_backend()]
    hint = cuda_fallback_hint(jax.default_backend())
    if hint:
        lines.append(hint)
    return lines
