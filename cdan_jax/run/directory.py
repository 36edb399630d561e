"""The run directory: its default name, the one check that refuses an unusable one, its creation.

train.py, table1 and `run_training` all ask `check_run_dir` before anything is created or compiled.
"""

from __future__ import annotations

import datetime as _dt
import os
import shutil
from pathlib import Path

from cdan_jax.config import ConfigError, TrainConfig


def default_run_dir(config: TrainConfig) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{config.algo.replace('+', '')}-{config.preset or 'custom'}"


def check_run_dir(run_dir: Path, *, overwrite: bool = False, resume: bool = False) -> None:
    """Refuses a run directory that cannot be used (ConfigError, one line), before anything is
    created or compiled: train.py, table1 and `prepare_run_dir` all ask here.

    A new run needs a missing or empty directory below a writable one; ``overwrite`` accepts a
    used run directory (its config.json; `prepare_run_dir` empties it), and never another
    directory with files in it, nor a symbolic link: a mistyped ``--run-dir . --overwrite`` must
    not delete a repository or a home. ``resume`` needs a run directory.
    """
    run_dir = Path(run_dir)
    flag = "--resume" if resume else "--run-dir"  # the flag that named this directory
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"{flag} {run_dir} is a file, not a directory")
    parent = run_dir
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"{flag} {run_dir}: {parent} is a file, not a directory")
    if parent.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {run_dir}: {parent} is not writable")
    if resume:
        if not run_dir.is_dir():
            raise ConfigError(f"--resume {run_dir}: no such run directory")
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"--resume {run_dir}: no config.json there (not a run directory)")
    elif run_dir.is_dir() and any(run_dir.iterdir()):
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"--run-dir {run_dir} holds files but is not a run directory (no config.json): "
                              "choose another --run-dir (--overwrite replaces only a run's directory)")
        if not overwrite:
            raise ConfigError(f"run directory {run_dir} exists; pass --overwrite to replace it, or continue it "
                              f"with: python train.py --resume {run_dir}")
        if run_dir.is_symlink():
            raise ConfigError(f"--run-dir {run_dir} is a symbolic link: --overwrite empties only a real "
                              f"directory; pass its target, {run_dir.resolve()}")


def prepare_run_dir(run_dir: Path, overwrite: bool, resume: bool) -> None:
    """`check_run_dir`, then creates the directory (emptied first with ``overwrite``).

    The emptying holds the old directory's lock, so a run still training there is refused
    (`lock_run_dir`) instead of having its files deleted under it while it goes on writing."""
    check_run_dir(run_dir, overwrite=overwrite, resume=resume)
    if overwrite and not resume and run_dir.is_dir():
        held = lock_run_dir(run_dir) if (run_dir / LOCK_FILE).exists() else None
        try:
            shutil.rmtree(run_dir)
        finally:
            if held is not None:
                held.close()
    run_dir.mkdir(parents=True, exist_ok=True)


LOCK_FILE = "run.lock"


def lock_run_dir(run_dir: Path):
    """Holds ``run_dir/run.lock`` (an exclusive `fcntl.flock`) until the returned file is closed, or
    the process ends: the kernel drops it then, so a killed run leaves no stale lock. A second
    process training in the same directory (two ``--resume`` of one run) is refused in one line
    (ConfigError) rather than interleaving its checkpoints and metrics with the first's. Where
    there is no fcntl (Windows), it locks nothing."""
    fh = open(Path(run_dir) / LOCK_FILE, "a")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return fh
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise ConfigError(f"{run_dir} is in use by another training process ({LOCK_FILE} is held); "
                          "wait for it to end or stop it first") from None
    return fh
