#!/usr/bin/env bash
# Issue 14's demonstration: `python train.py` with no arguments, as a user would run it from a
# copy of the project, stopped by SIGINT (Ctrl-C: the trainer saves and stops) after SECONDS.
#   bash benchmarks/probes/no_args_demo.sh OUT_DIR [SECONDS=75]
# Writes OUT_DIR/no_args_demo.log: the device line, the preset note and the first progress lines.
set -u
out=${1:?usage: no_args_demo.sh OUT_DIR [SECONDS]}; secs=${2:-75}
mkdir -p "$out"; out=$(cd "$out" && pwd)
src=$(cd "$(dirname "$0")/../.." && pwd)
work=$(mktemp -d)
cp -r "$src/train.py" "$src/cdan_jax" "$src/mazes" "$work/"
cd "$work" || exit 1
{
  echo "\$ cd $work && python train.py    # stopped with SIGINT after ${secs}s"
  timeout --signal=INT --kill-after=30 "$secs" python train.py 2>&1 | grep -v -i "warp"
  echo "rc=${PIPESTATUS[0]}"
  echo "--- run directory:"; ls -R runs 2>/dev/null | head -30
} > "$out/no_args_demo.log" 2>&1
