#!/usr/bin/env bash
# The prepared GPU check (README, "On a GPU").
#
#   bash scripts/gpu_check.sh pack   # here, after the CUDA build (scripts/setup-cuda.sh)
#   bash scripts/gpu_check.sh run    # on the GPU machine, from the same working tree
#
# `pack` fills gpu-check/ (ignored by git, travels with the working tree; well
# under 64 MiB): the stripped, compressed CUDA binary, a tiny archive recorded
# here, the CPU's f32 features of one PVR per encoder family and two CPU training
# runs to compare with. Weights are not packed: `run` rebuilds them on the device
# with `pvrkit pvr synth-weights` (closed-form, the same bytes everywhere).
#
# `run` needs nothing but the device's own software (bash, Python 3 with PyTorch,
# timm, transformers, its NVIDIA driver and PyTorch's CUDA libraries): it checks
# that the binary starts, encodes with every family at f32 and bf16 on CUDA and
# compares with the CPU, trains the MLP and the CT on CUDA against the CPU's loss
# curves, and times pvrkit against PyTorch at the same dtype and batch
# (scripts/gpu_check.py). It prints one table and writes $OUT/gpu_check.json
# (or gpu-check/out/gpu_check.json without $OUT).
#
# GPU_CHECK_DEVICE=cpu runs `run` on the CPU (a dry run of the script on a
# machine without a GPU, with the CPU binary); GPU_CHECK_PVRS="pixels random-resnet18"
# limits either half to those PVRs.
set -euo pipefail
cd "$(dirname "$0")/.."
pack_dir=gpu-check
# One PVR per encoder family; those with weights get closed-form ones.
read -r -a pvrs <<< "${GPU_CHECK_PVRS:-pixels random-resnet18 mocov2-resnet50 vc1-vitb16 clip-vitb16 timesformer-k400 videomae-k400 vivit-k400}"
log() { printf '\033[1m[gpu-check]\033[0m %s\n' "$*" >&2; }

needs_weights() { [ "$1" != pixels ] && [ "$1" != random-resnet18 ]; }

pack() {
  local cpu_bin=${PVRKIT_BIN:-target/release/pvrkit}
  local cuda_bin=${PVRKIT_CUDA_BIN:-target/cuda/release/pvrkit}
  [ -x "$cpu_bin" ] || { echo "error: no CPU build at $cpu_bin (bash scripts/setup.sh)" >&2; exit 1; }
  [ -x "$cuda_bin" ] || { echo "error: no CUDA build at $cuda_bin (README, \"On a GPU\")" >&2; exit 1; }
  export MUJOCO_GL=${MUJOCO_GL:-egl}
  rm -rf "$pack_dir" && mkdir -p "$pack_dir/cpu" "$pack_dir/runs"
  scratch=$(mktemp -d)
  trap 'rm -rf "$scratch"' EXIT

  log "the CUDA binary, stripped and compressed"
  strip -o "$scratch/pvrkit" "$cuda_bin"
  xz -T0 -9 -c "$scratch/pvrkit" > "$pack_dir/pvrkit.xz"

  # 16 steps are too few for the expert to succeed: the recorder keeps the failed seeds it
  # tried (18 train episodes) and one test episode, 304 frames in all.
  log "a tiny archive (drawer-open, 224 px, episodes of 16 steps)"
  "$cpu_bin" record --tasks drawer-open --train-episodes 2 --test-episodes 1 --image-size 224 \
    --max-steps 16 --keep-failed --render fast --workers 2 --out "$pack_dir/archive"

  # The training checks learn from mocov2-resnet50's 2048-d features (the paper's size).
  local encoded=("${pvrs[@]}")
  case " ${pvrs[*]} " in *" mocov2-resnet50 "*) ;; *) encoded+=(mocov2-resnet50) ;; esac
  for pvr in "${encoded[@]}"; do
    log "CPU features of $pvr (f32)"
    local weights=()
    if needs_weights "$pvr"; then
      "$cpu_bin" pvr synth-weights --pvr "$pvr" --out "$scratch/$pvr.safetensors" >/dev/null
      weights=(--weights "$scratch/$pvr.safetensors")
    fi
    # The video PVRs (slow on a CPU) on the test episode only, which is what `run` compares.
    local splits=()
    case "$pvr" in *-k400) splits=(--splits test) ;; esac
    "$cpu_bin" encode --archive "$pack_dir/archive" --pvr "$pvr" "${weights[@]}" "${splits[@]}" \
      --device cpu --cache "$pack_dir/cpu/$pvr" >/dev/null
  done

  log "CPU training runs to compare loss curves with: the MLP and the CT, 300 steps"
  "$cpu_bin" train --cache "$pack_dir/cpu/mocov2-resnet50" --task drawer-open --augment te --seeds 0 \
    --steps 300 --log-every 50 --device cpu --out "$pack_dir/runs/mlp" >/dev/null
  "$cpu_bin" train --cache "$pack_dir/cpu/mocov2-resnet50" --policy ct --task drawer-open --augment none \
    --seeds 0 --steps 300 --log-every 50 --device cpu --out "$pack_dir/runs/ct" >/dev/null
  log "packed: $(du -sh "$pack_dir" | cut -f1) in $pack_dir/ (the device takes 64 MiB with the working tree)"
}

run() {
  [ -f "$pack_dir/pvrkit.xz" ] || { echo "error: $pack_dir/ is not packed (bash scripts/gpu_check.sh pack)" >&2; exit 1; }
  local out=${OUT:-$pack_dir/out}
  mkdir -p "$out"
  local work
  work=$(mktemp -d)
  local device=${GPU_CHECK_DEVICE:-cuda}
  if [ "$device" = cuda ]; then
    python3 -c "import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], 'wb'))" \
      "$pack_dir/pvrkit.xz" "$work/pvrkit"
    chmod +x "$work/pvrkit"
    # shellcheck source=scripts/cuda_libs.sh
    . scripts/cuda_libs.sh
    cuda_libs "$work/pvrkit"
  else
    cp "${PVRKIT_BIN:-target/release/pvrkit}" "$work/pvrkit"
  fi
  log "binary: $("$work/pvrkit" --version) on $(uname -srm), glibc $(ldd --version | head -1 | awk '{print $NF}')"
  local quick=()
  [ "$device" = cuda ] || quick=(--quick)
  python3 scripts/gpu_check.py --pvrkit "$work/pvrkit" --pack "$pack_dir" --work "$work" --device "$device" \
    "${quick[@]}" --out "$out/gpu_check.json" "${pvrs[@]}"
}

case "${1:-}" in
  pack) pack ;;
  run) run ;;
  *) echo "usage: bash scripts/gpu_check.sh pack|run" >&2; exit 2 ;;
esac
