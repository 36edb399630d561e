"""XLA:CPU's concurrency-optimised scheduler against one training step that hung with it (CPU).

One `smoke`-preset training iteration of the baseline with `--value-hidden-sizes` of VALUE (default
4 x 256) and SEEDS vmapped (default 100,101), compiled ahead of time and then run, in a fresh
subprocess per setting of `--xla_cpu_enable_concurrency_optimized_scheduler` (true: XLA's default;
false: what `cdan_jax/__init__.py` sets), each under a time limit. A run that compiles and then
does not return within the limit is reported as hung. The JSON lands in benchmarks/results/.

    python benchmarks/probes/cpu_hang_check.py                        # about 3 minutes on 2 cores
    python benchmarks/probes/cpu_hang_check.py --value 256,256,256 --limit 60
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import os
import subprocess
import time

from benchmarks._common import environment_stamp, write_result
from cdan_jax import CPU_SCHEDULER_OPTION

CHILD = r"""
import sys, time
import cdan_jax  # noqa: F401  (would set the flag, but XLA_FLAGS already names it)
import jax
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import apply_preset
from cdan_jax.env import mazes
value, seeds = sys.argv[1], sys.argv[2]
cfg = apply_preset("smoke").replace(value_hidden_sizes=tuple(int(v) for v in value.split(",")),
                                    seeds=tuple(int(s) for s in seeds.split(",")))
tr = Trainer(cfg, maze_list=[mazes.resolve_maze("line"), mazes.resolve_maze("corner1")])
ts = tr.init(); data = tr.stage_data(0, 0, 1)
t = time.time(); step = tr.run_chunk.lower(ts, data).compile(); print("compiled", time.time() - t, flush=True)
t = time.time(); ts, m = step(ts, data); jax.block_until_ready(m); print("ran", time.time() - t, flush=True)
"""


def run_one(scheduler_on: bool, value: str, seeds: str, limit: float) -> dict:
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(CPU_SCHEDULER_OPTION)]
    flags.append(f"{CPU_SCHEDULER_OPTION}={'true' if scheduler_on else 'false'}")
    env = {**os.environ, "XLA_FLAGS": " ".join(flags), "JAX_PLATFORMS": "cpu"}
    t0 = time.time()
    try:
        p = subprocess.run([sys.executable, "-c", CHILD, value, seeds], env=env, capture_output=True,
                           text=True, timeout=limit)
        out, rc = p.stdout, p.returncode
    except subprocess.TimeoutExpired as e:
        out, rc = (e.stdout.decode() if isinstance(e.stdout, bytes) else e.stdout or ""), None
    lines = dict(line.split(" ", 1) for line in out.splitlines() if line.startswith(("compiled", "ran")))
    return {"scheduler": "on (XLA default)" if scheduler_on else "off (cdan_jax's setting)",
            "xla_flags": env["XLA_FLAGS"], "returncode": rc, "wall_s": round(time.time() - t0, 1),
            "compile_s": float(lines["compiled"]) if "compiled" in lines else None,
            "step_s": float(lines["ran"]) if "ran" in lines else None,
            "hung": "compiled" in lines and "ran" not in lines}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--value", default="256,256,256,256", help="--value-hidden-sizes of the run")
    p.add_argument("--seeds", default="100,101", help="vmapped seeds")
    p.add_argument("--limit", type=float, default=100.0, help="seconds per subprocess (compile included)")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="cpu_hang_check")
    a = p.parse_args(argv)
    out = {**environment_stamp(), "value_hidden_sizes": a.value, "seeds": a.seeds, "limit_s": a.limit,
           "cpu_count": os.cpu_count(), "rows": []}
    for on in (True, False):
        row = run_one(on, a.value, a.seeds, a.limit)
        print(row, flush=True)
        out["rows"].append(row)
        write_result(a.name, out, a.out_dir)


if __name__ == "__main__":
    main()
