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


CPU_SCHEDULER_OPTION = "--xla_cpu_enable_concurrency_optimized_scheduler"
CPU_SCHEDULER_FLAG = f"{CPU_SCHEDULER_OPTION}=false"


def _avoid_xla_cpu_scheduler_hang() -> None:
    """Turn off XLA:CPU's concurrency-optimised scheduler, unless XLA_FLAGS already sets it.

    With it on (jax 0.10.2, 2-core CPU), the training step of `--value-hidden-sizes 256,256,256,256`
    (4 or 5 layers of 256) with 2 or more vmapped seeds compiled and then never returned: 0% CPU,
    the main thread waiting on the result (`benchmarks/probes/cpu_hang_check.py` reproduces it).
    With the flag off it runs in 0.3 s. XLA reads XLA_FLAGS when the first backend starts, so this
    works only if cdan_jax is imported before the first jax computation (train.py, the benchmarks
    and the tests all do). The flag is CPU-only; jaxlib 0.10.2 and 0.11.2 both know it. Setting
    ``--xla_cpu_enable_concurrency_optimized_scheduler=true`` in XLA_FLAGS keeps XLA's default.
    """
    import os

    flags = os.environ.get("XLA_FLAGS", "")
    if CPU_SCHEDULER_OPTION.lstrip("-") not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {CPU_SCHEDULER_FLAG}".strip()


_quiet_mjx_warp_probe()
_avoid_xla_cpu_scheduler_hang()
