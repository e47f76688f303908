#!/usr/bin/env bash
# Long fuzz campaigns of pvrkit's file readers (docs/RELIABILITY.md): the
# harness of the tests' smoke campaign (tests/fuzz/), for longer and with a
# seed of its own. Findings are saved under target/tmp/fuzz-findings/.
#
#   bash scripts/fuzz.sh [SECONDS_PER_TARGET [SEED [TARGET...]]]
#   bash scripts/fuzz.sh 600 7 mcap_episode cache_episode
#
# PVRKIT_FUZZ_THREADS sets how many targets run at once (default: every core).
set -euo pipefail
cd "$(dirname "$0")/.."
export PVRKIT_FUZZ_SECONDS="${1:-600}"
export PVRKIT_FUZZ_SEED="${2:-$RANDOM}"
shift $(($# < 2 ? $# : 2))
threads="${PVRKIT_FUZZ_THREADS:-$(nproc)}"
echo "== fuzz: $PVRKIT_FUZZ_SECONDS s per target, seed $PVRKIT_FUZZ_SEED, $threads at once" >&2
cargo test --release --test fuzz -- --nocapture --test-threads "$threads" "$@"
