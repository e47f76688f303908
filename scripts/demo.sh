#!/usr/bin/env bash
# The main job on the embedded defaults (README): set-up, then record a small
# archive in MetaWorld and print what it holds.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
out="${1:-out/demo}"
pvrkit=.venv/bin/pvrkit
"$pvrkit" record --out "$out/archive" --tasks drawer-open,button-press-wall \
  --train-episodes 3 --test-episodes 2 --image-size 128 --render fast
"$pvrkit" archive validate "$out/archive"
"$pvrkit" archive info "$out/archive"
cat <<MSG

The archive is in $out/archive (one MCAP file per episode; open one in Foxglove, or
rerun with: rerun $out/archive/drawer-open/train/0.mcap).
Next: the paper's archive is  $pvrkit record --out archive  (10 tasks, 25 demos, 224x224).
MSG
