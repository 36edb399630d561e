#!/usr/bin/env bash
# Is a whole training run bit-repeatable? The same short train.py run twice under the same XLA flags,
# then their metrics.jsonl (but for the wall-clock columns) and results.json compared.
#   bash benchmarks/probes/train_determinism.sh OUT_DIR
# XLA_FLAGS is passed through, so `XLA_FLAGS=--xla_gpu_deterministic_ops=true bash ...` checks the
# flag that made the env's rollout repeatable on a GPU (benchmarks/results/determinism/).
# PRESET (default gpu), ITERS (iterations of the one stage, default 2) and T_RUN (seconds per run,
# default 120) set the size; PRESET=smoke runs it on a CPU. The second run reuses the first's
# compiled programs through a persistent cache, so it costs its training time only.
set -u
out=${1:?usage: train_determinism.sh OUT_DIR}
mkdir -p "$out"; out=$(cd "$out" && pwd)
cd "$(dirname "$0")/../.." || exit 1
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/train_det_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0
cur=$(mktemp -d)/line.curriculum; echo "$PWD/mazes/line.maze" > "$cur"
preset=${PRESET:-gpu}
per_iter=$(python -c "from cdan_jax.config import apply_preset; print(apply_preset('$preset').steps_per_iteration)" 2>/dev/null | tail -1)
for i in 1 2; do
  timeout "${T_RUN:-120}" python train.py --preset "$preset" --curriculum "$cur" --seeds 0 \
      --stage-steps $(( per_iter * ${ITERS:-2} )) --iterations-per-call 1 --eval-episodes 2 --eval-sampled false \
      --diversity-episodes 0 --run-dir "/tmp/train_det/run$i" --overwrite > "$out/run$i.log" 2>&1
  echo "run $i rc=$?" | tee -a "$out/run$i.log"
done
python - "$out" <<'EOF'
import json, sys
from pathlib import Path
from benchmarks._common import environment_stamp
from benchmarks.probes.summarize_run import read_metrics
from cdan_jax.runfiles import TIMING_KEYS
out = Path(sys.argv[1])
def rows(i):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in read_metrics(Path(f"/tmp/train_det/run{i}"))]
a, b = rows(1), rows(2)
differ = sorted({k for ra, rb in zip(a, b) for k in ra if json.dumps(ra.get(k)) != json.dumps(rb.get(k))})
res = {**environment_stamp(), "iterations": [len(a), len(b)],
       "metrics_identical": bool(a) and json.dumps(a) == json.dumps(b),
       "columns_that_differ": differ,
       "first_iteration_reward_per_step": [r[0].get("env/reward_per_step") if r else None for r in (a, b)],
       "results_identical": all(Path(f"/tmp/train_det/run{i}/results.json").exists() for i in (1, 2))
       and Path("/tmp/train_det/run1/results.json").read_text() == Path("/tmp/train_det/run2/results.json").read_text()}
(out / "train_determinism.json").write_text(json.dumps(res, indent=1) + "\n")
print(json.dumps({k: res[k] for k in ("xla_flags", "iterations", "metrics_identical", "results_identical",
                                      "first_iteration_reward_per_step")}, indent=1))
print("columns that differ:", len(differ), differ[:12])
EOF
