"""XLA:CPU settings against one training step that hung with them (CPU).

One training chunk of ALGO (default baseline) at PRESET (default smoke) with `--value-hidden-sizes`
of VALUE (default 4 x 256) and SEEDS vmapped (default 100,101), compiled ahead of time and then
run, in a fresh subprocess per row of XLA flags, each under a time limit. A run that compiles and
then does not return within the limit is reported as hung. The rows (--rows, comma-separated):
  xla      XLA's defaults (the concurrency-optimised scheduler on)
  cdan     what `cdan_jax/__init__.py` sets (that scheduler off)
  eigen1   cdan's setting plus --xla_cpu_multi_thread_eigen=false (single-threaded Eigen)
  nothunk  cdan's setting plus --xla_cpu_use_thunk_runtime=false (XLA:CPU's older runtime)
The JSON lands in benchmarks/results/.

    python benchmarks/probes/cpu_hang_check.py                        # about 3 minutes on 2 cores
    python benchmarks/probes/cpu_hang_check.py --value 256,256,256 --limit 60
    python benchmarks/probes/cpu_hang_check.py --algo de --preset paper-cpu --value preset --raw-inputs \
        --seeds 0,1,2 --rows cdan,eigen1 --limit 400 --name cpu_hang_check_de_paper_cpu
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
value, seeds, algo, preset, raw = sys.argv[1:6]
cfg = apply_preset(preset).replace(seeds=tuple(int(s) for s in seeds.split(",")), algo=algo)
if value != "preset":
    cfg = cfg.replace(value_hidden_sizes=tuple(int(v) for v in value.split(",")))
if raw == "1":
    cfg = cfg.replace(normalize_context=False, normalize_position=False)
cfg = cfg.validate()
tr = Trainer(cfg, maze_list=[mazes.resolve_maze("line"), mazes.resolve_maze("corner1")])
ts = tr.init(); data = tr.stage_data(0, 0, 1)
t = time.time(); step = tr.run_chunk.lower(ts, data).compile(); print("compiled", time.time() - t, flush=True)
t = time.time(); ts, m = step(ts, data); jax.block_until_ready(m); print("ran", time.time() - t, flush=True)
"""


EIGEN_OPTION = "--xla_cpu_multi_thread_eigen"
THUNK_OPTION = "--xla_cpu_use_thunk_runtime"
ROWS = {  # row name -> (description, flags it sets)
    "xla": ("on (XLA default)", [f"{CPU_SCHEDULER_OPTION}=true"]),
    "cdan": ("off (cdan_jax's setting)", [f"{CPU_SCHEDULER_OPTION}=false"]),
    "eigen1": ("off, single-threaded Eigen", [f"{CPU_SCHEDULER_OPTION}=false", f"{EIGEN_OPTION}=false"]),
    "nothunk": ("off, XLA:CPU's older runtime", [f"{CPU_SCHEDULER_OPTION}=false", f"{THUNK_OPTION}=false"]),
}


def run_one(row: str, value: str, seeds: str, limit: float, algo: str = "baseline", preset: str = "smoke",
            raw: bool = False) -> dict:
    described, set_flags = ROWS[row]
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
             if not f.startswith((CPU_SCHEDULER_OPTION, EIGEN_OPTION, THUNK_OPTION))] + set_flags
    env = {**os.environ, "XLA_FLAGS": " ".join(flags), "JAX_PLATFORMS": "cpu"}
    t0 = time.time()
    try:
        p = subprocess.run([sys.executable, "-c", CHILD, value, seeds, algo, preset, "1" if raw else "0"],
                           env=env, capture_output=True, text=True, timeout=limit)
        out, rc = p.stdout, p.returncode
    except subprocess.TimeoutExpired as e:
        out, rc = (e.stdout.decode() if isinstance(e.stdout, bytes) else e.stdout or ""), None
    lines = dict(line.split(" ", 1) for line in out.splitlines() if line.startswith(("compiled", "ran")))
    return {"row": row, "scheduler": described, "algo": algo, "preset": preset, "raw_inputs": raw,
            "xla_flags": env["XLA_FLAGS"], "returncode": rc, "wall_s": round(time.time() - t0, 1),
            "compile_s": float(lines["compiled"]) if "compiled" in lines else None,
            "step_s": float(lines["ran"]) if "ran" in lines else None,
            "hung": "compiled" in lines and "ran" not in lines}


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--value", default="256,256,256,256",
                   help="--value-hidden-sizes of the run ('preset': the preset's)")
    p.add_argument("--seeds", default="100,101", help="vmapped seeds")
    p.add_argument("--algo", default="baseline", help="the mode (baseline, de, sc, de+sc)")
    p.add_argument("--preset", default="smoke", help="the preset")
    p.add_argument("--raw-inputs", action="store_true", help="--normalize-context/position false")
    p.add_argument("--rows", default="xla,cdan", help="comma-separated rows of XLA flags: " + ", ".join(ROWS))
    p.add_argument("--limit", type=float, default=100.0, help="seconds per subprocess (compile included)")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="cpu_hang_check")
    a = p.parse_args(argv)
    out = {**environment_stamp(), "value_hidden_sizes": a.value, "seeds": a.seeds, "algo": a.algo, "preset": a.preset,
           "limit_s": a.limit, "cpu_count": os.cpu_count(), "rows": []}
    for name in a.rows.split(","):
        row = run_one(name, a.value, a.seeds, a.limit, a.algo, a.preset, a.raw_inputs)
        print(row, flush=True)
        out["rows"].append(row)
        write_result(a.name, out, a.out_dir)


if __name__ == "__main__":
    main()
