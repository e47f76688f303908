#!/usr/bin/env bash
# The test command (README): set-up, then every test — Rust unit and
# integration tests (release build, they run the real binary on real small
# data recorded in MetaWorld) and the Python recorder's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PVRKIT_BIN="$PWD/target/release/pvrkit"
export PVRKIT_PYTHON="$PWD/.venv/bin/python"
echo "== cargo test" >&2
cargo test --release --locked
echo "== pytest" >&2
.venv/bin/python -m pytest -q tests/python
