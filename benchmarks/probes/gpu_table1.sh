#!/usr/bin/env bash
# Table 1 for one model on one GPU call: the gpu preset, seeds 0,1,2 vmapped, into /tmp/t1/<algo>;
# the console log and a tarball of /tmp/t1 without the orbax checkpoints land in OUT_DIR.
#   bash benchmarks/probes/gpu_table1.sh OUT_DIR ALGO [table1 args ...]
# TT1 (seconds, default 580) bounds the run. The tarball is rewritten every 5 s while it runs and
# once at the end, so a run cut off by TT1, or by the device call's own limit first, still
# returns its metrics.jsonl as last written. File names carry the algo with '+' as '_' (t1_de_sc.*):
# the device tool does not return a file whose name holds a '+'. PRESET=smoke SEEDS=0 runs it at toy size on a CPU.
# Merge models from several calls with: python -m cdan_jax.run.table1 --collect --out DIR
set -u
O=$1; A=$2; shift 2
F=${A//+/_}
D=/tmp/t1; t0=$(date +%s)
# the script's own scratch directory: a warm device machine still holds the last call's, and
# table1 refuses to overwrite a run directory, so the next call stopped after 1 s
rm -rf "$D"; mkdir -p "$O" "$D"
# to a temp name, then renamed: a call killed mid-tar keeps the last whole tarball
snap() { tar czf "$O/t1_$F.tmp" --exclude=checkpoints -C /tmp t1 2>/dev/null \
    && mv "$O/t1_$F.tmp" "$O/t1_$F.tgz"; }
source "$(dirname "$0")/snapshots.sh"
snapshots_start 5
timeout "${TT1:-580}" python -m cdan_jax.run.table1 --preset "${PRESET:-gpu}" --seeds "${SEEDS:-0,1,2}" \
    --algos "$A" --out "$D" "$@" > "$O/t1_$F.log" 2>&1
echo "rc=$? wall=$(( $(date +%s) - t0 ))" >> "$O/t1_$F.log"
snapshots_stop
grep -v -i warp "$O/t1_$F.log" | tail -30
