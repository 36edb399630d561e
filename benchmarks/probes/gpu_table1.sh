#!/usr/bin/env bash
# Table 1 for one model on one GPU call: the gpu preset, seeds 0,1,2 vmapped, into /tmp/t1/<algo>;
# the console log and a tarball of /tmp/t1 without the orbax checkpoints land in OUT_DIR.
#   bash benchmarks/probes/gpu_table1.sh OUT_DIR ALGO [table1 args ...]
# TT1 (seconds, default 580) bounds the run; the tarball is written even when it is cut off, so a
# partial run's metrics.jsonl still comes back. File names carry the algo with '+' as '_' (t1_de_sc.*):
# the device tool does not return a file whose name holds a '+'. PRESET=smoke SEEDS=0 runs it at toy size on a CPU.
# Merge models from several calls with: python -m cdan_jax.run.table1 --collect --out DIR
set -u
O=$1; A=$2; shift 2
F=${A//+/_}
D=/tmp/t1; t0=$(date +%s)
timeout "${TT1:-580}" python -m cdan_jax.run.table1 --preset "${PRESET:-gpu}" --seeds "${SEEDS:-0,1,2}" \
    --algos "$A" --out "$D" "$@" > "$O/t1_$F.log" 2>&1
echo "rc=$? wall=$(( $(date +%s) - t0 ))" >> "$O/t1_$F.log"
tar czf "$O/t1_$F.tgz" --exclude=checkpoints -C /tmp t1
grep -v -i warp "$O/t1_$F.log" | tail -30
