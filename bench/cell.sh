#!/usr/bin/env bash
# One full-size cell of the paper's grid (studies/cell.toml), timed by
# `study run`'s own records, then its cost per stage:
#
#   bash bench/cell.sh [study run options, e.g. --until encode]
#
# After bash scripts/setup.sh. The PVRs' closed-form full-size weights go to
# out/cell-weights/ (made once). Interrupted, the same command resumes; the
# table at the end covers every part run so far, and out/cell/cell.json holds
# it for `python3 bench/ray_projection.py --cell out/cell/cell.json`.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
pvrkit=target/release/pvrkit
weights=out/cell-weights
mkdir -p "$weights"
for pvr in r3m-resnet50 vit-vitb16; do
  [ -f "$weights/$pvr.safetensors" ] || "$pvrkit" pvr synth-weights --pvr "$pvr" --out "$weights/$pvr.safetensors"
done
PVRKIT_WEIGHTS="$weights" "$pvrkit" study run studies/cell.toml "$@"
.venv/bin/python bench/cell_timing.py out/cell --json out/cell/cell.json
