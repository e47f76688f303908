#!/usr/bin/env bash
# The Ray executor's overhead: the demo study's train + evaluate stages (studies/demo.toml:
# 38 policies, 2 evaluation episodes each, and the tables) run by the local executor and by
# the Ray executor on a local Ray of this machine's CPUs, one after the other, from the same
# recorded archive, caches, metrics and probes (made once, first). docs/BENCHMARKS.md has the
# figures; the target is Ray's wall time within 10% of the local executor's.
#
#   bash bench/ray_bench.sh            # after bash scripts/setup.sh
#   BENCH_DIR=/tmp/x bash bench/ray_bench.sh
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${BENCH_DIR:-/tmp/pvrkit-ray-bench}"
pvrkit="$repo/.venv/bin/pvrkit"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
mkdir -p "$work"

# The demo study with its outputs in ./out of each directory.
study() {
  mkdir -p "$work/$1"
  sed 's|^out = .*|out = "out"|' "$repo/studies/demo.toml" > "$work/$1/demo.toml"
}
study prepared
if [ ! -f "$work/prepared/out/probe/random-resnet18.json" ]; then
  echo "preparing: record, encode, metrics, probe (local executor)" >&2
  (cd "$work/prepared" && "$pvrkit" study run demo.toml --until probe > /dev/null)
fi

seconds() { python3 -c 'import time; print(f"{time.time():.3f}")'; }
declare -A wall
for executor in local ray; do
  rm -rf "${work:?}/$executor"
  study "$executor"
  cp -r "$work/prepared/out" "$work/$executor/out"
  rm -rf "$work/$executor/out/runs" "$work/$executor/out/eval"
  echo "timing $executor: train + evaluate" >&2
  start=$(seconds)
  (cd "$work/$executor" && "$pvrkit" study run demo.toml --until evaluate --executor "$executor" \
    > "$work/$executor.log" 2>&1)
  end=$(seconds)
  wall[$executor]=$(python3 -c "print(f'{$end - $start:.1f}')")
  echo "  $executor: ${wall[$executor]} s (log $work/$executor.log)" >&2
done
cmp -s "$work/local/out/eval/summary.json" "$work/ray/out/eval/summary.json" \
  && same="same summary.json" || same="summary.json DIFFERS"
python3 -c "
local, ray = ${wall[local]}, ${wall[ray]}
print(f'| $(nproc) cores | local {local:.1f} s | ray {ray:.1f} s | ray / local {ray / local:.3f} | overhead {100 * (ray / local - 1):+.1f}% | $same |')
"
