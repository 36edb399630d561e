#!/usr/bin/env bash
# CDAN probes on one GPU: each variant trains the first two CAM mazes (line, corner1) with the
# gpu preset (4096 envs per seed, 20.48M env steps per stage), probe seeds vmapped in one program.
#   bash benchmarks/probes/gpu_probe.sh OUT_DIR SEEDS PER_RUN_TIMEOUT NAME='ARGS' [NAME='ARGS' ...]
# Each finished (or timed-out) run appends one line to OUT_DIR/probes.jsonl as soon as it ends
# (benchmarks/probes/summarize_run.py); the console log goes to OUT_DIR/probes.log.
# PROBE_PRESET=smoke runs the same script at toy size on a CPU. PROBE_RUN_ROOT (default: a fresh temp
# dir) holds the run directories: point it under the device's $OUT so a call cut off by its time limit
# still returns each run's metrics.jsonl and results.json as written so far.
set -u
out=$1; seeds=$2; tmo=$3; shift 3
# A persistent compile cache: a call repeated on a warm machine (after a take-back, say) skips the
# compiles, which took 44-118 s per program on an H200. Results are unchanged: the same executable.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/cdan_jax_compile_cache}
mkdir -p "$out"
cur=$(mktemp -d)/two.curriculum
printf '%s\n' "$PWD/mazes/line.maze" "$PWD/mazes/corner1.maze" > "$cur"
for spec in "$@"; do
  name=${spec%%=*}; args=${spec#*=}
  rd=${PROBE_RUN_ROOT:-$(mktemp -d)}/$name; t0=$(date +%s)
  echo "== $name: $args" | tee -a "$out/probes.log"
  # shellcheck disable=SC2086
  timeout "$tmo" python train.py --preset "${PROBE_PRESET:-gpu}" --curriculum "$cur" --seeds "$seeds" --diversity-episodes 0 \
      --run-dir "$rd" $args 2>&1 | grep -v -i "warp" | tee -a "$out/probes.log" | grep -E "done:|finished|error|Error" 
  echo "rc=${PIPESTATUS[0]}" | tee -a "$out/probes.log"
  python benchmarks/probes/summarize_run.py "$rd" "$name" --wall $(( $(date +%s) - t0 )) >> "$out/probes.jsonl"
done
