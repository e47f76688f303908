#!/usr/bin/env bash
# The main job on the embedded defaults (README): set-up, then record a small
# archive in MetaWorld, encode it with the two weight-free PVRs, measure
# entanglement and the progression probe, and train the BC policy (shortened).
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
for pvr in pixels random-resnet18; do
  "$pvrkit" encode --archive "$out/archive" --pvr "$pvr" --cache "$out/cache/$pvr"
  "$pvrkit" metrics --cache "$out/cache/$pvr" --json "$out/metrics-$pvr.json"
  "$pvrkit" probe --cache "$out/cache/$pvr" --json "$out/probe-$pvr.json"
done
# The paper's BC policy, shortened: none / FLARE / TE on one task, two seeds each.
for augment in none flare te; do
  "$pvrkit" train --cache "$out/cache/random-resnet18" --task drawer-open --augment "$augment" \
    --seeds 0..2 --steps 2000 --out "$out/runs"
done
cat <<MSG

The archive is in $out/archive (one MCAP file per episode; open one in Foxglove, or
rerun with: rerun $out/archive/drawer-open/train/0.mcap).
Feature caches: $out/cache/<pvr>/ (Parquet; pandas.read_parquet reads each as one table).
Metrics and probe results: $out/metrics-<pvr>.json, $out/probe-<pvr>.json.
Policies: $out/runs/random-resnet18/drawer-open/<augment>/seed<k>/ (weights.safetensors, run.json).
Next, the paper's setting: $pvrkit record --out archive  (10 tasks, 25 demos, 224x224),
then pvrkit encode --pvr <id> --weights <file> for each PVR of  pvrkit pvr list.
MSG
