"""A run's checkpoints (orbax): save, restore into a template, fall back past unreadable ones.

The run directory's ``checkpoints/`` holds them (every `checkpoint_every` iterations and each stage
end); a checkpoint that does not restore is moved to ``checkpoints.corrupt/``, and one of another
state layout (another version of the trainer) is refused with `CheckpointLayoutError`. The log filters here
keep a failed restore's noise (absl / orbax logs, asyncio's unraisable closed-loop errors and
never-retrieved futures) off the console, and nothing else.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from cdan_jax.config import ConfigError


class CheckpointError(RuntimeError):
    """No checkpoint of a run directory could be restored."""


class CheckpointLayoutError(ConfigError):
    """A checkpoint that reads fine but holds a training state of another layout (another version
    of the trainer wrote it): refused in one line, with nothing moved or cut back."""


def first_line(e: BaseException) -> str:
    """The exception's type and the first line of its message (at most 200 characters)."""
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200] if text else ''}"


class _QuietLogs:
    """Silences absl / orbax logging (and with it their tracebacks) around a restore attempt."""

    NAMES = ("absl", "orbax", "orbax.checkpoint")

    def __enter__(self):
        import logging

        self._saved = [(logging.getLogger(n), logging.getLogger(n).level) for n in self.NAMES]
        for lg, _ in self._saved:
            lg.setLevel(logging.CRITICAL + 1)
        return self

    def __exit__(self, *exc):
        for lg, level in self._saved:
            lg.setLevel(level)
        return False


def _drop_closed_loop_errors() -> None:
    """Before restore attempts that may fail: when orbax's read of a truncated checkpoint fails,
    tensorstore's callbacks for the reads still in flight try to post to orbax's event loop, which
    the failure closed, and each "RuntimeError: Event loop is closed" goes to
    ``sys.unraisablehook`` (hundreds of traceback lines on stderr; seen in CI). Drop exactly
    those; every other unraisable exception still reaches the previous hook."""
    previous = sys.unraisablehook
    if getattr(previous, "_cdan_drops_closed_loop", False):
        return

    def hook(u):
        if isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed":
            return
        previous(u)

    hook._cdan_drops_closed_loop = True
    sys.unraisablehook = hook
    import logging

    logging.getLogger("asyncio").addFilter(_drop_failed_restore_futures)


def _from_checkpoint_io(exc: BaseException | None) -> bool:
    """Whether an exception was raised in orbax / tensorstore code, or is the closed-loop error."""
    if exc is None:
        return False
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return True
    tb = exc.__traceback__
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if "orbax" in name or "tensorstore" in name:
            return True
        tb = tb.tb_next
    return False


_NEVER_RETRIEVED = ("Future exception was never retrieved", "Task exception was never retrieved")
_failed_restores = 0  # restore attempts of this process that failed (their reads may still be in flight)


def _drop_failed_restore_futures(record) -> bool:
    """asyncio logs "Future / Task exception was never retrieved" when a future or task of a
    failed restore's in-flight reads is garbage-collected, possibly long after the restore (seen
    in the fault tests, once with a traceback through asyncio alone). Drop those records when the
    exception came from orbax / tensorstore, or once a restore of this process has failed: the
    trainer itself runs no asyncio code, so orbax's orphaned reads are then the only source."""
    if not str(record.msg).startswith(_NEVER_RETRIEVED):
        return True
    exc = record.exc_info[1] if record.exc_info else None
    return not (_failed_restores > 0 or _from_checkpoint_io(exc))


def _weak_like(template_leaf, x):
    """`x` with the weak type of `template_leaf`: orbax restores every array strongly typed, and a
    weak-typed leaf that comes back strong would give the jitted step a new signature (a second
    compile on resume)."""
    if not getattr(template_leaf, "weak_type", False) or getattr(x, "weak_type", True):
        return x
    try:
        from jax._src.lax import lax as _lax  # no public API sets the weak type

        return _lax._convert_element_type(x, np.dtype(x.dtype), weak_type=True)
    except Exception:  # a later jax: one more compile, nothing worse
        return x


class Checkpoints:
    """orbax CheckpointManager: the TrainState pytree plus a JSON of host progress.

    orbax writes each checkpoint into a temporary directory and renames it when
    complete, so a process killed mid-save leaves the previous checkpoint intact; the
    leftover temporary directory is removed the next time the manager opens. orbax
    lists finalized steps (`all_steps`) but does not verify their contents, so
    `restore_newest_good` tries them newest first.
    """

    def __init__(self, directory: Path, max_to_keep: int = 2, meta: dict | None = None):
        """``meta``: JSON saved with every checkpoint's progress under ``"run"`` (the trainer's
        what-was-trained record: `run.loop` checks it on resume)."""
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self._meta = meta
        self.directory = Path(directory).resolve()
        self._saves = 0
        with _QuietLogs():
            self.manager = ocp.CheckpointManager(
                self.directory,
                options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                     cleanup_tmp_directories=True),
                item_names=("state", "progress"))

    @staticmethod
    def _flat(state) -> dict:
        # orbax refuses zero-size arrays (mjx.Data has several, e.g. `act`): save the
        # non-empty leaves by position; restore fills the empty ones from the template.
        return {f"leaf_{i:05d}": x for i, x in enumerate(jax.tree.leaves(state)) if x.size > 0}

    def save(self, state, progress: dict) -> None:
        """Saves as the next checkpoint number (progress says where in the curriculum it is)."""
        ocp = self._ocp
        latest = self.manager.latest_step()
        step = 0 if latest is None else latest + 1
        self._saves += 1
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(self._flat(state)),
            progress=ocp.args.JsonSave(progress if self._meta is None else {**progress, "run": self._meta})), force=True)
        # fault injection for the tests: SIGKILL while this save is still being written
        if os.environ.get("CDAN_FAULT_KILL_IN_SAVE") == str(self._saves):
            import signal

            os.kill(os.getpid(), signal.SIGKILL)
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def path(self, step: int) -> Path:
        return self.directory / str(step)

    def restore(self, step: int, template):
        """Restores into the structure of `template` (a fresh `trainer.init()`, or its
        `jax.eval_shape`: empty leaves are then made as zeros)."""
        import jax.numpy as jnp

        ocp = self._ocp
        leaves, treedef = jax.tree.flatten(template)
        abstract = {k: jax.ShapeDtypeStruct(x.shape, x.dtype) for k, x in self._flat(template).items()}
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), progress=ocp.args.JsonRestore()))
        saved, progress = out["state"], out["progress"]
        if not isinstance(progress, dict) or not {"stage", "stage_iteration", "iteration", "evals"} <= set(progress):
            raise CheckpointError("its progress record lacks stage / iteration")
        restored = []
        for i, x in enumerate(leaves):
            y = saved.get(f"leaf_{i:05d}")
            if y is None:
                y = x if isinstance(x, jax.Array) else jnp.zeros(x.shape, x.dtype)
            elif getattr(y, "committed", False):
                # orbax places arrays on a device explicitly ("committed"), a fresh init does not; the
                # jitted step would otherwise lower to another program (sharding annotations): a compile
                # that the persistent cache of a fresh run cannot serve. Multi-device runs re-place the state.
                y = jax.device_put(np.asarray(y))
            restored.append(_weak_like(x, y))
        return jax.tree.unflatten(treedef, restored), progress

    def layout_difference(self, step: int, template) -> str | None:
        """How the saved state's arrays differ from `template`'s (their number, or the first
        array whose shape or dtype differs), from the checkpoint's metadata alone; None where they
        agree, or where the metadata does not read (a corrupt checkpoint: `restore` then fails)."""
        try:
            with _QuietLogs(), self._ocp.StandardCheckpointer() as c:
                saved_meta = c.metadata(self.path(step) / "state")
            tree = getattr(saved_meta, "item_metadata", saved_meta)  # orbax 0.11+: StepMetadata; before: the tree
            saved = {k: (tuple(v.shape), np.dtype(v.dtype)) for k, v in tree.items()}
        except Exception:
            return None
        want = {k: (tuple(x.shape), np.dtype(x.dtype)) for k, x in self._flat(template).items()}
        if saved == want:
            return None
        if saved.keys() != want.keys():
            return f"{len(saved)} saved arrays, {len(want)} in this trainer's state"
        k = next(k for k in sorted(want) if saved[k] != want[k])
        where = jax.tree_util.keystr(jax.tree_util.tree_flatten_with_path(template)[0][int(k[len("leaf_"):])][0])
        return (f"array {k}, {where}: saved {list(saved[k][0])} {saved[k][1]}, "
                f"this trainer's {list(want[k][0])} {want[k][1]}")

    def restore_newest_good(self, template, log: Callable[[str], None] = print, set_aside: bool = True):
        """(state, progress, step) of the newest checkpoint that restores, or None if there is none.

        A checkpoint that fails to restore (truncated or corrupt files) is named in one line and
        moved to ``checkpoints.corrupt/`` next to the checkpoint directory (so that it neither
        shadows nor, through max_to_keep, deletes the good ones), and the previous one is tried.
        A readable checkpoint of another state layout raises `CheckpointLayoutError` instead:
        its older siblings have that layout too, and setting them all aside would start the run
        over from scratch.
        """
        _drop_closed_loop_errors()
        for step in reversed(self.steps()):
            diff = self.layout_difference(step, template)
            if diff is not None:
                raise CheckpointLayoutError(
                    f"checkpoint {self.path(step)} holds a training state of another layout ({diff}): another "
                    "version of cdan_jax wrote it (environment.jsonl names each start's commit), or the run's "
                    "config.json was edited since. Resume it with that version and config; nothing in the run "
                    "directory was moved")
            try:
                with _QuietLogs():
                    state, progress = self.restore(step, template)
                return state, progress, step
            except Exception as e:  # anything orbax / tensorstore / json raise for bad files
                global _failed_restores
                _failed_restores += 1
                older = [s for s in self.steps() if s < step]
                log(f"checkpoint {self.path(step)} is unreadable ({first_line(e)}); "
                    + (f"falling back to checkpoint {older[-1]}" if older else "no older checkpoint"))
                if set_aside:
                    self._set_aside(step)
        return None

    def _set_aside(self, step: int) -> None:
        aside = self.directory.parent / (self.directory.name + ".corrupt")
        aside.mkdir(exist_ok=True)
        target = aside / str(step)
        n = 1
        while target.exists():
            target, n = aside / f"{step}.{n}", n + 1
        shutil.move(str(self.path(step)), str(target))
        self.manager.reload()

    def close(self):
        self.manager.close()
