#!/usr/bin/env bash
# Runs the cargo-fuzz targets (nightly, libFuzzer + AddressSanitizer, debug assertions on) for a fixed
# number of inputs each, and prints one line per target: inputs run, seconds, inputs per second, and
# the outcome. A crash stops that target; its input lands in fuzz/artifacts/<target>/ (copy it to
# fuzz/regressions/<target>/ once fixed, so the stable smoke tests replay it).
#
#   fuzz/run.sh                      # every target, 10 M inputs each
#   RUNS=100000 fuzz/run.sh kitti_png frames_depth
#   MAX_TIME=600 fuzz/run.sh         # at most 10 minutes a target (then the count is what it reached)
#
# Needs: rustup's nightly toolchain and `cargo install cargo-fuzz --locked`. Runs under nice 19.
set -euo pipefail
cd "$(dirname "$0")"
RUNS=${RUNS:-10000000}
MAX_TIME=${MAX_TIME:-0}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR_FUZZ:-$PWD/target}
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  mapfile -t targets < <(cargo +nightly fuzz list --fuzz-dir .)
fi
nice -n 19 cargo +nightly fuzz build -a --fuzz-dir . >/dev/null
mkdir -p logs
printf '%-20s %12s %8s %10s  %s\n' target inputs seconds "inputs/s" outcome
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t" "artifacts/$t"
  seeds=()
  [ -d "seeds/$t" ] && seeds+=("seeds/$t")
  [ -d "regressions/$t" ] && seeds+=("regressions/$t")
  start=$(date +%s.%N)
  set +e
  # -max_len 4096: the wire headers are 440-1000 bytes; PNG/scan/text inputs of a few KB reach every
  # parser state. -rss_limit_mb: a reader that sizes a buffer from a header it did
  # not bound shows up as an out-of-memory crash (a single allocation over it, too).
  nice -n 19 cargo +nightly fuzz run -a --fuzz-dir . "$t" "corpus/$t" "${seeds[@]}" -- \
    -runs="$RUNS" -max_total_time="$MAX_TIME" -max_len=4096 -timeout=10 -rss_limit_mb=2048 \
    -artifact_prefix="artifacts/$t/" -print_final_stats=1 >"logs/$t.log" 2>&1
  rc=$?
  set -e
  secs=$(echo "$(date +%s.%N) - $start" | bc)
  # libFuzzer's own time when it finished ("Done N runs in S second(s)"), else the wall time.
  done_s=$(grep -o 'Done [0-9]* runs in [0-9]* second' "logs/$t.log" | awk '{print $5}' || true)
  [ -n "$done_s" ] && [ "$done_s" -gt 0 ] && secs=$done_s
  runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "logs/$t.log" | grep -o '[0-9]*$' || echo 0)
  if [ $rc -eq 0 ]; then outcome="no crash"; else
    outcome="CRASH (rc $rc): $(grep -m1 -E 'panicked|ERROR: (AddressSanitizer|libFuzzer)' "logs/$t.log" || echo "see fuzz/logs/$t.log")"
  fi
  printf '%-20s %12s %8.0f %10.0f  %s\n' "$t" "${runs:-0}" "$secs" "$(echo "${runs:-0} / $secs" | bc -l)" "$outcome"
done
