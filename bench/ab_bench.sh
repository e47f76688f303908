#!/usr/bin/env bash
# Two pvrkit binaries, the same work, alternating on this machine: a regression
# check of a refactor (docs/BENCHMARKS.md "Refactors"). Times `pvrkit encode`
# (random-resnet18 over an archive), `pvrkit train` (the paper's MLP, two
# seeds side by side, on a pixels cache of that archive) and `pvrkit metrics`
# (ten times over, on the random-resnet18 cache), ROUNDS times each,
# and prints the median wall time of each and NEW/OLD (below 1: NEW is faster).
#
#   bash bench/ab_bench.sh OLD_BINARY NEW_BINARY ARCHIVE [ROUNDS] [STEPS]
#   e.g. ARCHIVE=target/tmp/shared/tiny-archive/archive (made by cargo test)
set -euo pipefail
old="$1"; new="$2"; archive="$3"; rounds="${4:-3}"; steps="${5:-2000}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
export MUJOCO_GL="${MUJOCO_GL:-egl}"
"$new" encode --archive "$archive" --pvr pixels --cache "$work/pixels" > /dev/null
task="$(basename "$(ls -d "$archive"/*/ | head -n 1)")"
seconds() {
  local start=$EPOCHREALTIME
  "$@" > /dev/null 2>&1 || { echo "failed: $*" >&2; exit 1; }
  awk -v a="$start" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.2f", b - a }'
}
declare -A times
for round in $(seq "$rounds"); do
  for which in old new; do
    binary="${!which}"
    rm -rf "$work/enc-$which" "$work/runs-$which"
    times[encode-$which]+="$(seconds "$binary" encode --archive "$archive" --pvr random-resnet18 --cache "$work/enc-$which") "
    times[train-$which]+="$(seconds "$binary" train --cache "$work/pixels" --task "$task" --seeds 0..2 --steps "$steps" --out "$work/runs-$which") "
    times[metrics-$which]+="$(seconds bash -c "for i in 1 2 3 4 5 6 7 8 9 10; do \"$binary\" metrics --cache \"$work/enc-$which\" || exit 1; done") "
  done
done
median() { tr ' ' '\n' | grep -v '^$' | sort -g | awk '{a[NR]=$1} END {print (NR%2) ? a[(NR+1)/2] : (a[NR/2]+a[NR/2+1])/2}'; }
echo "load: $(uptime | sed 's/.*load/load/')"
for stage in encode train metrics; do
  o=$(echo "${times[$stage-old]}" | median); n=$(echo "${times[$stage-new]}" | median)
  printf '%-7s old %6.2f s  new %6.2f s  new/old %.3f   (runs: old %s| new %s)\n' \
    "$stage" "$o" "$n" "$(awk -v n="$n" -v o="$o" 'BEGIN { print n / o }')" "${times[$stage-old]}" "${times[$stage-new]}"
done
