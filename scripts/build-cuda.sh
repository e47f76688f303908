#!/usr/bin/env bash
# The CUDA build of pvrkit on any machine, GPU or not (README, "On a GPU"): NVIDIA's
# CUDA 13.0 compiler and libraries from PyPI (scripts/setup-cuda.sh), then
# `cargo build --release --features cuda` into target/cuda/, beside the CPU build.
#
#   bash scripts/build-cuda.sh        # target/cuda/release/pvrkit
#
# Not part of CI: on a fresh 2-core machine the feature's compile alone (candle's CUDA
# kernels, ~13 min of nvcc, then cudarc and the crates above it) takes ~22 min as
# `cargo check` and ~25 min as the release build (docs/BENCHMARKS.md), past what the
# 35-minute CI budget leaves. The binary needs the NVIDIA driver's libcuda.so.1 to
# start, so it runs only on a GPU machine (scripts/cuda_libs.sh finds the rest there).
# CUDA_COMPUTE_CAP (default 90: H100 and H200) chooses the GPU the kernels are for.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-cuda.sh
# shellcheck source=/dev/null
. .cuda/env.sh
cargo build --release --locked --features cuda --target-dir target/cuda
echo "built target/cuda/release/pvrkit (CUDA $CUDA_COMPUTE_CAP)" >&2
