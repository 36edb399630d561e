"""cdan_jax: CDAN continual reinforcement learning on Continual Ant Maze, in JAX/MJX."""

__version__ = "0.1.0"


def _quiet_mjx_warp_probe() -> None:
    """Hide MJX's probe of its optional Warp backend.

    ``import mujoco.mjx`` tries ``import warp`` (NVIDIA Warp, an alternative GPU backend this
    project does not use) and prints ``Failed to import warp: ...`` and ``Failed to import
    mujoco_warp: ...`` when it is not installed: noise in every command. This finder wraps the
    execution of that one module and drops exactly those lines from its stdout; anything else
    it prints passes through. ``CDAN_SHOW_WARP_PROBE=1`` leaves the module alone.
    """
    import contextlib
    import importlib.abc
    import io
    import os
    import sys

    if os.environ.get("CDAN_SHOW_WARP_PROBE") == "1" or "mujoco.mjx.warp" in sys.modules:
        return

    class _Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name != "mujoco.mjx.warp":
                return None
            sys.meta_path.remove(self)
            for finder in sys.meta_path:
                find = getattr(finder, "find_spec", None)
                spec = find(name, path, target) if find else None
                if spec is not None and spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    run = spec.loader.exec_module

                    def exec_module(module, _run=run):
                        buf = io.StringIO()
                        try:
                            with contextlib.redirect_stdout(buf):
                                _run(module)
                        finally:
                            for line in buf.getvalue().splitlines():
                                if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
                                    print(line)

                    spec.loader.exec_module = exec_module
                    return spec
            return None

    sys.meta_path.insert(0, _Finder())


_quiet_mjx_warp_probe()
