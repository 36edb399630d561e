#!/usr/bin/env bash
# Unpack one gpu_table1.sh call's files into a committed results directory:
#   bash benchmarks/probes/unpack_table1.sh FILES_AT ALGO DEST [ROW]
# FILES_AT holds t1_<algo>.tgz, t1_<algo>.log and device.txt (the device tool's files_at; <algo> with
# '+' as '_'). DEST/ROW (ROW defaults to that name, e.g. de_sc) gets the run's config.json,
# environment.jsonl, results.{json,csv,md} and metrics.jsonl as metrics.jsonl.xz (xz -9); DEST gets
# run_ROW.log and device_ROW.txt. Checkpoints, eval npz files and TensorBoard events are left out, as
# in every committed run. Nothing is written unless every file is there, and nothing existing is
# replaced. It prints the stages evaluated and the log's rc line, with a warning for a run cut short,
# and another for one that evaluated every stage but did not exit with rc 0.
# Then: python -m cdan_jax.run.table1 --collect --out DEST
set -euo pipefail
[ $# -ge 3 ] || { sed -n 2,10p "$0" >&2; exit 2; }
src=$1; algo=$2; dest=$3; f=${algo//+/_}; row=${4:-$f}
for x in "$src/t1_$f.tgz" "$src/t1_$f.log" "$src/device.txt"; do
  [ -f "$x" ] || { echo "error: no $x" >&2; exit 2; }
done
for x in "$dest/$row" "$dest/run_$row.log" "$dest/device_$row.txt"; do
  [ ! -e "$x" ] || { echo "error: $x exists: move it first" >&2; exit 2; }
done
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
tar xzf "$src/t1_$f.tgz" -C "$tmp"
run=$tmp/t1/$f
keep="config.json environment.jsonl results.json results.csv results.md metrics.jsonl"
for x in $keep; do
  [ -f "$run/$x" ] || { echo "error: the tarball has no t1/$f/$x (a run killed before its first evaluation has no results files)" >&2; exit 2; }
done
# the stages are counted by table1.stages_done, the rule the pairing and the row labels use; counted
# before anything is written, so a python that cannot import cdan_jax leaves DEST as it was
summary=$(PYTHONPATH="$(cd "$(dirname "$0")/../.." && pwd)${PYTHONPATH:+:$PYTHONPATH}" \
python3 - "$run/results.json" "$src/t1_$f.log" "$dest/$row/results.json" <<'PY'
import json, sys
from cdan_jax.run.table1 import stages_done
res = json.load(open(sys.argv[1]))
done, total = stages_done(res), len(res["mazes"])
rc = [line.strip() for line in open(sys.argv[2]) if line.startswith("rc=")]
print(f"{sys.argv[3]}: {done} of {total} stages evaluated; log: {rc[-1] if rc else 'no rc line'}")
if done < total:
    print("warning: the run did not finish its curriculum: its 'final' numbers are an earlier stage's")
elif not rc or not rc[-1].startswith("rc=0 "):
    # e.g. gpu_table1.sh's TT1 timeout reached in the checkpoint save after the last evaluation
    print("warning: every stage was evaluated, but the run did not exit with rc 0: results.json holds every "
          "stage (check that results.md and .csv, written after it, do too); the final checkpoint, not "
          "committed, may be missing")
PY
)
mkdir -p "$tmp/out" "$dest"
for x in ${keep% metrics.jsonl}; do cp "$run/$x" "$tmp/out/"; done
xz -9 -c "$run/metrics.jsonl" > "$tmp/out/metrics.jsonl.xz"
mv "$tmp/out" "$dest/$row"  # whole or not at all
cp "$src/t1_$f.log" "$dest/run_$row.log"
cp "$src/device.txt" "$dest/device_$row.txt"
echo "$summary"
