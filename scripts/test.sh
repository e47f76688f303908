#!/usr/bin/env bash
# The test command (README): set-up, then every test — Rust unit and
# integration tests (release build, they run the real binary on real small
# data recorded in MetaWorld) and the Python side's tests (pytest).
#
# The two suites run side by side once everything is built: each spends much of
# its time on one core (a MetaWorld process starting, a subprocess waiting on
# another), so together they keep both of a small machine's cores busy. Their
# outputs are printed one after the other, cargo's first.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PVRKIT_BIN="$PWD/target/release/pvrkit"
export PVRKIT_PYTHON="$PWD/.venv/bin/python"

echo "== building the tests (release: the dependencies set-up compiled are reused)" >&2
cargo test --release --locked --no-run

logs="$(mktemp -d)"
trap 'rm -rf "$logs"' EXIT
started=$SECONDS
.venv/bin/python -m pytest -q tests/python > "$logs/pytest.log" 2>&1 &
pytest_pid=$!
echo "== cargo test (pytest runs alongside; its output follows)" >&2
cargo_status=0
cargo test --release --locked || cargo_status=$?
pytest_status=0
wait "$pytest_pid" || pytest_status=$?
echo "== pytest" >&2
cat "$logs/pytest.log"
echo "== tests took $((SECONDS - started)) s (cargo test exit $cargo_status, pytest exit $pytest_status)" >&2
[ "$cargo_status" -eq 0 ] && [ "$pytest_status" -eq 0 ]
