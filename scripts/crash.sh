#!/usr/bin/env bash
# The full crash-injection run (docs/RELIABILITY.md): tests/crash.rs with
# POINTS kill points per command (default 20; CI runs 2) from SEED (default
# 0), one command at a time, then the table of what the points found.
#
#   bash scripts/crash.sh [POINTS [SEED]]
set -euo pipefail
cd "$(dirname "$0")/.."
points="${1:-20}"
seed="${2:-0}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
results=target/tmp/crash-results  # the tests' CARGO_TARGET_TMPDIR is target/tmp
rm -rf "$results"
started=$SECONDS
status=0
PVRKIT_CRASH_POINTS="$points" PVRKIT_CRASH_SEED="$seed" \
  cargo test --release --locked --test crash -- --test-threads 1 || status=$?
python3 - "$results" <<'PY'
import json, pathlib, sys
rows = [json.loads(p.read_text()) for p in sorted(pathlib.Path(sys.argv[1]).glob("*.json"))]
order = ["record", "encode", "train", "evaluate", "study"]
rows.sort(key=lambda r: order.index(r["command"]) if r["command"] in order else len(order))
head = ["command", "points", "at a random time", "at a random Rust write", "at a random Python write",
        "killed before the end", "resumed equal", "stale locks taken over", "temp files left", "failures",
        "uninterrupted run (s)", "its atomic writes (Rust)", "its Python writes", "points' time (s)"]
keys = ["command", "points", "by_time", "by_write", "by_python_write", "killed", "resumed_equal",
        "locks_taken_over", "temp_files_left", "failures", "reference_seconds", "writes", "python_writes",
        "seconds"]
print("| " + " | ".join(head) + " |")
print("|" + "---|" * len(head))
for row in rows:
    print("| " + " | ".join(str(row.get(k, "")) for k in keys) + " |")
if rows:
    print(f"\nseed {rows[0]['seed']}; every point's failure, if any, is in the test's output above")
PY
echo "crash injection took $((SECONDS - started)) s" >&2
exit "$status"
