#!/usr/bin/env bash
# Table 1 for one model on one GPU call: the gpu preset, seeds 0,1,2 vmapped, into /tmp/t1/<algo>;
# the console log and a tarball of /tmp/t1 without the orbax checkpoints land in OUT_DIR.
#   bash benchmarks/probes/gpu_table1.sh OUT_DIR ALGO [table1 args ...]
# TT1 (seconds, default 530) bounds the run; the tarball is written even when it is cut off, so a
# partial run's metrics.jsonl still comes back. PRESET=smoke SEEDS=0 runs it at toy size on a CPU.
# Merge models from several calls with: python -m cdan_jax.run.table1 --collect --out DIR
set -u
O=$1; A=$2; shift 2
D=/tmp/t1; t0=$(date +%s)
timeout "${TT1:-530}" python -m cdan_jax.run.table1 --preset "${PRESET:-gpu}" --seeds "${SEEDS:-0,1,2}" \
    --algos "$A" --out "$D" "$@" > "$O/t1_$A.log" 2>&1
echo "rc=$? wall=$(( $(date +%s) - t0 ))" >> "$O/t1_$A.log"
tar czf "$O/t1_$A.tgz" --exclude=checkpoints -C /tmp t1
grep -v -i warp "$O/t1_$A.log" | tail -30
