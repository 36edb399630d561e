"""XLA:CPU's fusion emitters against its legacy elemental emitters: compile time and training speed (CPU).

`tests/conftest.py` compiles with `--xla_cpu_use_fusion_emitters=false`, which halves the compile
of an MJX env step. This measures what the flag does to a training run: per setting, a fresh
subprocess (XLA reads its flags once, when the backend starts) builds the trainer of PRESET on the
two probe mazes, compiles one chunk of the training step ahead of time, then runs CHUNKS chunks and
reports env steps/s over them (the first chunk after the compile is left out as a warm-up). The
settings alternate (A B A B ...) for ROUNDS rounds, so a drift of the machine's speed hits both; the
ratio is the per-round ratio, legacy over fusion, and its mean. Two processes cannot share one
XLA backend with different flags, so this is the nearest to a same-process baseline there is.

    python benchmarks/cpu_compile_flags.py                       # smoke preset, 2 rounds, ~6 min on 2 cores
    python benchmarks/cpu_compile_flags.py --preset paper-cpu --chunks 3

Extra XLA flags (`--xla-flags`, e.g. the suite's `--xla_backend_optimization_level=0`) apply to
both settings. The JSON lands in benchmarks/results/.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import argparse
import json
import os
import statistics
import subprocess
import time

from benchmarks._common import environment_stamp, write_result

OPTION = "--xla_cpu_use_fusion_emitters"

CHILD = r"""
import json, sys, time
import jax
from benchmarks._common import two_maze_curriculum
from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import apply_preset
preset, algo, chunks = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = apply_preset(preset).replace(curriculum=str(two_maze_curriculum()), algo=algo, seeds=(0,)).validate()
tr = Trainer(cfg)
ts = tr.init(); data = tr.stage_data(0, 0)
t = time.perf_counter(); step = tr.run_chunk.lower(ts, data).compile(); compile_s = time.perf_counter() - t
ts, m = step(ts, data); jax.block_until_ready(m)  # warm-up
t = time.perf_counter()
for i in range(chunks):
    ts, m = step(ts, tr.stage_data(0, 1 + i * cfg.iterations_per_call)); jax.block_until_ready(m)
run_s = time.perf_counter() - t
steps = chunks * cfg.iterations_per_call * cfg.num_envs * cfg.unroll_length
print("RESULT " + json.dumps({"compile_s": compile_s, "run_s": run_s, "env_steps": steps,
                              "env_steps_per_s": steps / run_s}), flush=True)
"""


def run_one(fusion: bool, a) -> dict:
    flags = [f for f in (os.environ.get("XLA_FLAGS", "") + " " + a.xla_flags).split() if not f.startswith(OPTION)]
    flags.append(f"{OPTION}={'true' if fusion else 'false'}")
    env = {**os.environ, "XLA_FLAGS": " ".join(flags), "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1])}
    t0 = time.time()
    p = subprocess.run([sys.executable, "-c", CHILD, a.preset, a.algo, str(a.chunks)], env=env,
                       capture_output=True, text=True, timeout=a.limit)
    res = [json.loads(ln[7:]) for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not res:
        raise SystemExit(f"the {'fusion' if fusion else 'legacy'} run failed (rc {p.returncode}):\n{p.stderr[-3000:]}")
    return {"emitters": "fusion (XLA default)" if fusion else "legacy elemental", "xla_flags": env["XLA_FLAGS"],
            "wall_s": round(time.time() - t0, 1), **{k: round(v, 3) for k, v in res[0].items()}}


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="smoke", help="train.py preset of the measured trainer")
    p.add_argument("--algo", default="baseline", help="baseline | de | sc | de+sc")
    p.add_argument("--chunks", type=int, default=4, help="timed chunks of the training step per run")
    p.add_argument("--rounds", type=int, default=2, help="A B rounds (fusion, then legacy, each round)")
    p.add_argument("--xla-flags", default="", help="extra XLA flags for both settings")
    p.add_argument("--limit", type=float, default=900.0, help="seconds per subprocess")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default=None, help="result file name (default cpu_compile_flags_<preset>)")
    a = p.parse_args(argv)
    name = a.name or f"cpu_compile_flags_{a.preset}"
    out = {**environment_stamp(), "preset": a.preset, "algo": a.algo, "chunks": a.chunks,
           "extra_xla_flags": a.xla_flags, "cpu_count": os.cpu_count(), "rows": []}
    for r in range(a.rounds):
        for fusion in (True, False):
            row = {"round": r, **run_one(fusion, a)}
            print(row, flush=True)
            out["rows"].append(row)
            write_result(name, out, a.out_dir)
    pairs = [(out["rows"][i], out["rows"][i + 1]) for i in range(0, len(out["rows"]), 2)]
    out["legacy_over_fusion"] = {
        key: {"per_round": [round(b[key] / f[key], 3) for f, b in pairs],
              "mean": round(statistics.mean(b[key] / f[key] for f, b in pairs), 3)}
        for key in ("compile_s", "env_steps_per_s")}
    print(json.dumps(out["legacy_over_fusion"]), flush=True)
    write_result(name, out, a.out_dir)


if __name__ == "__main__":
    main()
