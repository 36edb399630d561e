"""Where a result came from: the device, the package versions, the XLA flags, the commit, the command.

One source for the stamp that every benchmark JSON carries (`benchmarks/_common.py` re-exports
it) and that a training run appends to its run directory's `environment.jsonl`, one line per
process that trained there (the first start, then each `--resume`). The XLA flags are part of it
because they change what a GPU computes: with XLA's default GPU ops the env's rollout is not
bit-repeatable, and `--xla_gpu_deterministic_ops=true` makes it so
(`benchmarks/results/determinism/`).
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "orbax-checkpoint", "numpy")


def package_versions() -> dict[str, str | None]:
    """The installed version of each of `PACKAGES` (None where one is not installed)."""
    versions: dict[str, str | None] = {}
    for p in PACKAGES:
        try:
            versions[p] = importlib.metadata.version(p)
        except importlib.metadata.PackageNotFoundError:
            versions[p] = None
    return versions


def git_commit(path: Path | None = None) -> str | None:
    """HEAD of the git checkout holding `path` (default: this package), with ``+dirty`` when tracked
    files differ from it; None outside a checkout (an installed copy, a device's copied tree)."""
    where = Path(path or __file__).resolve()
    where = where if where.is_dir() else where.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def environment_stamp() -> dict:
    """Device name, package versions, XLA flags, commit and the exact command, for every result file.

    Starts JAX's backend if nothing has yet (it asks for the devices).
    """
    import jax

    dev = jax.devices()[0]
    return {
        "device": getattr(dev, "device_kind", str(dev)),
        "platform": dev.platform,
        "device_count": jax.device_count(),
        "process_count": jax.process_count(),
        "python": platform.python_version(),
        "versions": package_versions(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "git_commit": git_commit(),
        "command": " ".join(shlex.quote(a) for a in ["python"] + sys.argv),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
