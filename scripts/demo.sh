#!/usr/bin/env bash
# The main job on the embedded defaults (README): set-up, then the demo study
# (studies/demo.toml): record a small archive in MetaWorld, encode it with the
# three weight-free PVRs, measure entanglement and the progression probe, train
# the BC policy with none / FLARE / TE and a small causal transformer
# (shortened), evaluate every policy in closed loop, write the report and a
# rerun recording.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
study="${1:-studies/demo.toml}"
.venv/bin/pvrkit study run "$study"
if [ "$study" = studies/demo.toml ]; then
    # Record once, reuse many: a second study over the demo's archive and caches.
    echo "=== a second study over the same archive and caches (studies/demo-reuse.toml)" >&2
    .venv/bin/pvrkit study run studies/demo-reuse.toml
    .venv/bin/pvrkit study status studies/demo-reuse.toml
fi
cat <<MSG

What next:
  . .venv/bin/activate                  # pvrkit, python with pvrkit + rerun on PATH
  pvrkit study status $study
  rerun out/demo/inspect/*.rrd          # frames, PCA trajectories, similarity (needs a display)
  rerun out/demo/archive/drawer-open/train/0.mcap
  pvrkit cache ls out/demo/cache        # the caches, their keys and the studies that use them
  python -c "import glob, pvrkit; d = pvrkit.read_cache(glob.glob('out/demo/cache/pixels-*')[0]); print(d['features'].shape)"

The paper's full study with real weights (10 tasks, 25 demos, 14 PVRs, 5 seeds, 80K steps):
  put each PVR's published checkpoint in a directory as <id>.pth (pvrkit pvr list names them), then
  PVRKIT_WEIGHTS=that-directory pvrkit study run studies/paper.toml
MSG
