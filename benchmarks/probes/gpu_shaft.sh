#!/usr/bin/env bash
# The context / position probe on the three-maze `shaft.curriculum` (line, maze1, maze2) at the gpu
# preset, probe seeds vmapped: the rows run side by side as separate processes on one GPU (one
# process of 3 seeds x 4096 envs does not fill an H100; XLA_PYTHON_CLIENT_PREALLOCATE=false lets them
# share its memory), each through benchmarks/probes/gpu_probe.sh into OUT_DIR/<row>/probes.jsonl.
#   bash benchmarks/probes/gpu_shaft.sh OUT_DIR [ROWS]      ROWS: comma-separated (default raw,ref,descraw)
#     raw      baseline, context and torso x-y raw (--normalize-context/position false; the default
#              since 2026-12-24, passed anyway so the row means the same on any commit)
#     ref      baseline, everything normalised (the preset before 2026-12-24)
#     rawctx   baseline, the context raw, torso x-y normalised (which of raw's two inputs matters)
#     descraw  de+sc, context and torso x-y raw
#     headraw  the next-state head alone (de+sc with DE and SC weights 0), context and torso x-y raw
#     deraw    de (the head with DE), context and torso x-y raw
#     scraw    sc (the head with SC and the memory), context and torso x-y raw
#     descw0raw  de+sc with --sc-weight 0 (de in de+sc's batch, the memory kept), context and x-y raw
#     mix      baseline, everything normalised, --task-distribution mix (the new maze half of each stage)
#     mixraw   baseline, raw context and x-y, --task-distribution mix
#     descmixraw  de+sc, raw context and x-y, --task-distribution mix
#   issue 10's points one at a time: descraw with one CDAN choice set to its other variant
#     descactor    --state-head actor (the paper's wording: the head on the actor's trunk)
#     descl1sum    --state-loss-reduction sum (the paper's eq. 4: the L1 summed over dimensions)
#     descadamsep  --aux-optimizer separate (DE / SC steps with their own Adam)
#     descdiscold  --disc-input pred --disc-loss window (the discriminator on predicted windows,
#                  window-mean logits)
#     descclip5    --disc-loss-clip 5 (the authors' per-example clip of the cross entropy)
#     descscsoft   --sc-loss soft_label --sc-replace beaten (the paper's eq. 5)
#     descctx0     --context-random-size 0 (the authors' context: the one-hot maze part alone)
#     descscsum    --sc-reduction sum (the authors' summed hidden-state L2; with the gpu preset's 64
#                  replayed windows, their 0.0033 is their scale; the CPU probe, 16 windows, used 0.0132)
#   beyond the paper
#     descdivr     --diversity-reward 0.3 (the discriminator's log q(c | real states) paid to the actor)
# SEEDS (default 100,101,102) and TMO (per-row seconds, default 530) set the rest; PROBE_PRESET=smoke
# runs it at toy size on a CPU. OUT_DIR/runs.tgz (the run directories without checkpoints, eval
# files or events) is rewritten every 5 s, so a call cut off by its time limit still returns them.
# Read the rows: the first read-out is maze2's zero-shot NSD after stage 2 (0.0 in every committed
# normalised run: benchmarks/results/cdan_probes/README.md, seventh session of 2026-12-16).
set -u
out=$1; rows=${2:-raw,ref,descraw}
common="--curriculum $PWD/benchmarks/probes/shaft.curriculum --eval-sampled false"
raw="--normalize-context false --normalize-position false"
norm="--normalize-context true --normalize-position true"
mix="--task-distribution mix"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PROBE_RUN_ROOT=${PROBE_RUN_ROOT:-/tmp/shaft_runs}
rm -rf "$PROBE_RUN_ROOT"; mkdir -p "$out" "$PROBE_RUN_ROOT"
# to a temp name, then renamed: a call killed mid-tar keeps the last whole tarball
snap() { tar czf "$out/runs.tmp" --exclude=checkpoints --exclude=eval --exclude='events*' \
    -C "$(dirname "$PROBE_RUN_ROOT")" "$(basename "$PROBE_RUN_ROOT")" 2>/dev/null \
    && mv "$out/runs.tmp" "$out/runs.tgz"; }
source "$(dirname "$0")/snapshots.sh"
snapshots_start 5
pids=()
for row in ${rows//,/ }; do
  case $row in
    raw) args="$common $raw" ;;
    ref) args="$common $norm" ;;
    rawctx) args="$common --normalize-context false --normalize-position true" ;;
    descraw) args="--algo de+sc $common $raw" ;;
    headraw) args="--algo de+sc --de-weight 0 --sc-weight 0 $common $raw" ;;
    deraw) args="--algo de $common $raw" ;;
    scraw) args="--algo sc $common $raw" ;;
    descw0raw) args="--algo de+sc --sc-weight 0 $common $raw" ;;
    mix) args="$common $norm $mix" ;;
    mixraw) args="$common $raw $mix" ;;
    descmixraw) args="--algo de+sc $common $raw $mix" ;;
    descactor) args="--algo de+sc $common $raw --state-head actor" ;;
    descl1sum) args="--algo de+sc $common $raw --state-loss-reduction sum" ;;
    descadamsep) args="--algo de+sc $common $raw --aux-optimizer separate" ;;
    descdiscold) args="--algo de+sc $common $raw --disc-input pred --disc-loss window" ;;
    descclip5) args="--algo de+sc $common $raw --disc-loss-clip 5" ;;
    descscsoft) args="--algo de+sc $common $raw --sc-loss soft_label --sc-replace beaten" ;;
    descctx0) args="--algo de+sc $common $raw --context-random-size 0" ;;
    descdivr) args="--algo de+sc $common $raw --diversity-reward 0.3" ;;
    descscsum) args="--algo de+sc $common $raw --sc-reduction sum" ;;
    *) echo "unknown row $row (raw, ref, rawctx, descraw, headraw, deraw, scraw, descw0raw, mix, mixraw, descmixraw," \
            "descactor, descl1sum, descadamsep, descdiscold, descclip5, descscsoft, descctx0, descdivr, descscsum)" >&2; kill "$SNAPSHOTS_PID"; exit 2 ;;
  esac
  bash benchmarks/probes/gpu_probe.sh "$out/$row" "${SEEDS:-100,101,102}" "${TMO:-530}" "$row=$args" > /dev/null 2>&1 &
  pids+=($!); sleep 3  # staggered: the compiles do not start in the same second
done
wait "${pids[@]}"; snapshots_stop
grep -h -E "done:|rc=" "$out"/*/probes.log
