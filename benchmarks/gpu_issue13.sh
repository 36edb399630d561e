#!/usr/bin/env bash
# Issue 13 on one GPU, in one call: the same-env peer benchmark (brax's PPO vs ours), the
# env profile / wall options, and seeds vmapped in one program. Each benchmark runs under
# its own `timeout` and writes its JSON into OUT as each row is measured, so a benchmark
# cut short still leaves its finished rows. At most 4 files land in OUT:
#   gpu_issue13.log  peer_ppo.json  env_profile.json  seed_scaling.json
#
#   bash benchmarks/gpu_issue13.sh "$OUT"           # GPU: about 9 minutes on an H100
#   bash benchmarks/gpu_issue13.sh /tmp/out13 --tiny  # CPU check of every code path, tiny sizes
#
# Budgets (H100, full mode): peer 255 s (2 stages x 9.83M env steps each for both trainers,
# 4096 envs), profile 150 s (the env_profile variants at 16384 envs, in priority order: about
# 10 of its 15 fit), then the seeds (1, 8, 2, 4 seeds x 4096 envs: the informative pair first)
# until DEADLINE, seconds from this script's start (default 530, for a 540-600 s call): their
# four compiles alone take about 120 s, so they get whatever the two before them leave. Each
# benchmark's timeout is also cut to the time left before DEADLINE. Override with
# PEER_STAGE_STEPS, PROFILE_SIZES, PROFILE_VARIANTS, SEED_COUNTS, T_PEER, T_PROFILE, T_SEEDS,
# DEADLINE; PEER_OURS_SET='lr_decay=false ...' (space-separated FIELD=VALUE) passes --ours-set
# to the peer benchmark.
set -u
OUT=${1:?usage: bash benchmarks/gpu_issue13.sh OUT_DIR [--tiny]}
MODE=${2:-}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
PY=${PYTHON:-python}
command -v "$PY" >/dev/null 2>&1 || PY=python3
LOG="$OUT/gpu_issue13.log"
: > "$LOG"
say() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$LOG"; }

if [ "$MODE" = "--tiny" ]; then
  PEER_ARGS=(--tiny)
  PROFILE_ARGS=(--sizes "${PROFILE_SIZES:-14}" --steps 3 --repeats 1)
  SEED_ARGS=(--preset smoke --seed-counts "${SEED_COUNTS:-1,2}" --seed-envs 16 --iterations-per-call 1 --calls 1)
  T_PEER=${T_PEER:-900}; T_PROFILE=${T_PROFILE:-900}; T_SEEDS=${T_SEEDS:-600}
else
  PEER_ARGS=(--num-envs 4096 --stage-steps "${PEER_STAGE_STEPS:-9830400}")
  for kv in ${PEER_OURS_SET:-}; do PEER_ARGS+=(--ours-set "$kv"); done
  PROFILE_ARGS=(--sizes "${PROFILE_SIZES:-16384}" --steps 50 --repeats 2)
  SEED_ARGS=(--preset gpu --seed-counts "${SEED_COUNTS:-1,8,2,4}" --seed-envs 4096 --iterations-per-call 2 --calls 1)
  T_PEER=${T_PEER:-255}; T_PROFILE=${T_PROFILE:-150}; T_SEEDS=${T_SEEDS:-}; DEADLINE=${DEADLINE:-530}
fi
if [ -n "${PROFILE_VARIANTS:-}" ]; then PROFILE_ARGS+=(--variants "$PROFILE_VARIANTS"); fi

say "issue13 on $(hostname), python: $($PY -c 'import sys; print(sys.version.split()[0])'), out: $OUT"
$PY -c 'import jax; print("jax", jax.__version__, jax.devices())' >> "$LOG" 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >> "$LOG" 2>&1 || true

run() {  # run NAME TIMEOUT_S CMD...  (TIMEOUT_S empty: until DEADLINE; either way cut to DEADLINE)
  local name=$1 t=$2; shift 2
  if [ -n "${DEADLINE:-}" ]; then
    local left=$((DEADLINE - SECONDS - 5))
    if [ -z "$t" ] || [ "$t" -gt "$left" ]; then t=$left; fi
    if [ "$t" -lt 15 ]; then say "skip $name: ${left}s left before DEADLINE=${DEADLINE}s"; return; fi
  fi
  say "start $name (timeout ${t}s): $*"
  local t0=$SECONDS
  timeout --signal=TERM --kill-after=10 "$t" "$@" >> "$LOG" 2>&1
  local rc=$?
  say "end $name rc=$rc after $((SECONDS - t0))s"
}

run peer_ppo "$T_PEER" $PY benchmarks/peer_ppo.py "${PEER_ARGS[@]}" --out-dir "$OUT" --name peer_ppo
run env_profile "$T_PROFILE" $PY benchmarks/env_profile.py "${PROFILE_ARGS[@]}" --out-dir "$OUT" --name env_profile
run seeds "$T_SEEDS" $PY benchmarks/train_throughput.py --sizes '' "${SEED_ARGS[@]}" --out-dir "$OUT" --name seed_scaling
say "done; files in $OUT:"
ls -la "$OUT" | tee -a "$LOG"
