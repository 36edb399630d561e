# Sourced by the GPU-call scripts (gpu_shaft.sh, gpu_table1.sh): snapshots of a run's files while it
# runs, so a call cut off by the device's time limit still returns them. The caller defines `snap`
# (one tar to a temp name, then renamed: a kill mid-tar keeps the last whole tarball).
#   snapshots_start [SECONDS]   snap every SECONDS (default 5) in the background
# The callers snap every 5 s: a tar of a run's files takes well under a second, and at 20 s a
# call cut by the device's limit lost the stage it had just evaluated (cdan_probes/
# seeds_gpu_h100_s103_105/README.md: results.json of stage 5 returned, stage 6 was on the console).
#   snapshots_stop              end the loop, then one final snap
# The loop's TERM trap runs only after a tar in progress has ended (bash defers a trap until the
# foreground command returns), and snapshots_stop waits for it: no tar of the loop is still running
# when the final one starts.
snapshots_start() {
  (trap 'exit 0' TERM; while :; do sleep "${1:-5}" & wait $!; snap; done) &
  SNAPSHOTS_PID=$!
}
snapshots_stop() {
  kill "$SNAPSHOTS_PID" 2>/dev/null; wait "$SNAPSHOTS_PID" 2>/dev/null
  snap
}
