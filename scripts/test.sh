#!/usr/bin/env bash
# The test command (README): set-up, then every test — Rust unit and
# integration tests (release build, they run the real binary on real small
# data recorded in MetaWorld) and the Python side's tests (pytest).
#
# The suites run one after the other: each keeps both cores of a small machine
# busy on its own (two test threads, recorders and evaluations with two
# workers); run side by side they saved 26 s of 300 (docs/BENCHMARKS.md), not
# worth interleaving their output.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PVRKIT_BIN="$PWD/target/release/pvrkit"
export PVRKIT_PYTHON="$PWD/.venv/bin/python"
started=$SECONDS
echo "== cargo test (release: the dependencies set-up compiled are reused)" >&2
cargo test --release --locked
echo "== pytest" >&2
.venv/bin/python -m pytest -q tests/python
echo "== tests took $((SECONDS - started)) s" >&2
