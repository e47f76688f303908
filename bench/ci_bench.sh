#!/usr/bin/env bash
# Wall time of CI (`CI=true bash .ci/run`) from a fresh clone, per step, for one or
# more revisions, one after the other on this machine: each gets a new clone
# (empty target/, new .venv) and an empty CARGO_HOME (crates downloaded again) and
# pip runs without its cache. System packages installed by an earlier run stay.
#
#   bash bench/ci_bench.sh HEAD                # this revision
#   bash bench/ci_bench.sh cd957a3 HEAD        # a baseline, then this one (docs/BENCHMARKS.md)
#
# Prints one row per revision: pip, binary, Python module, test build, tests, total
# (wall seconds, read off the set-up's and test script's own progress lines), and
# the CPU seconds (user + system) of the whole run, which a busy machine inflates
# far less than wall time.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${BENCH_DIR:-/tmp/pvrkit-ci-bench}"
mkdir -p "$work"
stamp() { python3 -u -c '
import sys, time
t0 = time.time()
for line in sys.stdin:
    sys.stdout.write(f"{time.time() - t0:8.1f} {line}")'; }
# Seconds at the first line matching each marker, in order; the step is the gap to the next.
steps() { python3 - "$1" <<'PY'
import re, sys
lines = open(sys.argv[1], errors="replace").read().splitlines()
def at(pattern):
    for line in lines:
        if re.search(pattern, line):
            return float(line.split()[0])
    return None
marks = [
    ("pip", r"installing Python dependencies"),
    ("binary", r"building pvrkit \(release\)"),
    ("module", r"building the pvrkit Python module"),
    ("test build", r"== (building the tests|cargo test)"),
    ("tests", r"Running unittests"),
]
times = [at(p) for _, p in marks]
end = float(lines[-1].split()[0]) if lines else 0.0
row = []
for i, (name, _) in enumerate(marks):
    start = times[i]
    following = [t for t in times[i + 1:] if t is not None] + [end]
    row.append(f"{name} {following[0] - start:.0f}" if start is not None else f"{name} -")
print(" | ".join(row) + f" | total {end:.0f}")
PY
}
for rev in "$@"; do
  sha="$(git -C "$repo" rev-parse --short "$rev")"
  dir="$work/$sha"
  rm -rf "$dir" "$work/cargo-home-$sha"
  git clone -q "$repo" "$dir"
  git -C "$dir" checkout -q "$sha"
  log="$work/$sha.log"
  echo "== $sha: CI=true bash .ci/run in $dir (log: $log)" >&2
  status=0
  ( cd "$dir" && CI=true CARGO_HOME="$work/cargo-home-$sha" PATH="$HOME/.cargo/bin:$PATH" \
      PIP_NO_CACHE_DIR=1 /usr/bin/time -f "cpu %U user %S system" -o "$work/$sha.cpu" \
      bash .ci/run < /dev/null 2>&1 ) | stamp > "$log" || status=$?
  echo "$sha (exit $status): $(steps "$log") | $(cat "$work/$sha.cpu") (uptime: $(uptime | sed 's/.*load/load/'))"
done
