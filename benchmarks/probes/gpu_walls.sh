#!/usr/bin/env bash
# Issue 13's one-slot walls on one GPU call: what `benchmarks/README.md` ("Missed wall contacts")
# says would decide them.
#   1. env_profile.py: plain ant, analytic collider + frictionless walls (the fastest layout that
#      keeps every contact), and the same with one slot per foot, each against the plain ant in the
#      same run: OUT_DIR/env_profile.json (written row by row).
#   2. one training run with the one-slot walls at PRESET (default gpu), seed SEED (default 0), so
#      a trained gait meets the walls: its metrics.jsonl logs env/missed_contact (spheres per step
#      on a box no slot held) and env/missed_depth_max (the deepest such overlap, metres), and its
#      results give NSD beside Table 1's same-seed baseline. OUT_DIR/walls_run.tgz (config,
#      results, metrics.jsonl; no checkpoints, eval files or events) is rewritten every 5 s.
#   bash benchmarks/probes/gpu_walls.sh OUT_DIR
# T_PROFILE (default 120) and T_TRAIN (default 400) bound the two parts, in seconds. PARTS (default
# profile,train) picks the parts, so the two can go into separate device calls.
# PROFILE_SIZES (default 16384), PRESET, SEED override; PRESET=smoke PROFILE_SIZES=32 runs it on a CPU.
set -u
out=${1:?usage: gpu_walls.sh OUT_DIR}
mkdir -p "$out"; out=$(cd "$out" && pwd)
cd "$(dirname "$0")/../.." || exit 1
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
steps=50; [ "${PRESET:-gpu}" = smoke ] && steps=5
parts=,${PARTS:-profile,train},
if [[ $parts == *,profile,* ]]; then
timeout "${T_PROFILE:-120}" python benchmarks/env_profile.py --sizes "${PROFILE_SIZES:-16384}" --steps "$steps" \
    --repeats 2 --variants plain:step,analytic_condim1:step,analytic_condim1_foot1:step --out-dir "$out" \
    > "$out/env_profile.log" 2>&1
echo "profile rc=$?" >> "$out/env_profile.log"
grep -v -i warp "$out/env_profile.log" | grep -E "envs=|rc="
fi
[[ $parts == *,train,* ]] || exit 0
run=/tmp/walls_run; rm -rf "$run"
snap() { tar czf "$out/walls_run.tmp" --exclude=checkpoints --exclude=eval --exclude='events*' \
    -C "$(dirname "$run")" "$(basename "$run")" 2>/dev/null && mv "$out/walls_run.tmp" "$out/walls_run.tgz"; }
source "$(dirname "$0")/snapshots.sh"
snapshots_start 5
timeout "${T_TRAIN:-400}" python train.py --preset "${PRESET:-gpu}" --seeds "${SEED:-0}" --foot-slots 1 \
    --wall-collider analytic --wall-condim 1 --run-dir "$run" > "$out/walls_run.log" 2>&1
echo "train rc=$?" >> "$out/walls_run.log"
snapshots_stop
grep -E "done:|finished|rc=" "$out/walls_run.log"
