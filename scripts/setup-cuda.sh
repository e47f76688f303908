#!/usr/bin/env bash
# Sets up, in .cuda/, what `cargo build --release --locked --features cuda` needs on a
# machine with no GPU and no CUDA toolkit: NVIDIA's CUDA 13.0 pieces from their PyPI
# wheels (nvcc, headers, link-time libraries), laid out the way the build scripts look
# for them, and .cuda/env.sh to source before cargo:
#
#   bash scripts/setup-cuda.sh && source .cuda/env.sh
#   cargo build --release --locked --features cuda
#
# Idempotent: a second run with the same pins does nothing but re-check the layout.
# Needs python3 (>= 3.9) with pip, and gcc (for the libcuda link stub, below).
#
# Why these pins: the device runs NVIDIA driver 580 (CUDA 13.0), whose JIT accepts PTX
# only up to the ISA that CUDA 13.0's nvcc writes (.version 9.0), so nvcc must be 13.0.x,
# not the newest. The libraries are the exact versions that PyTorch 2.11 (cu130) pulls in
# through `cuda-toolkit[...]==13.0.2`, so the binary links against the same sonames
# (libcudart.so.13, libcublas.so.13, libcublasLt.so.13, libcurand.so.10, libnvrtc.so.13)
# that the device's torch install provides at run time. `cuda-toolkit==13.0.2` itself is
# installed too (an empty meta-package): pip then fails if any pin below drifts from it.
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\033[1m[setup-cuda]\033[0m %s\n' "$*" >&2; }

pins=(
  "cuda-toolkit[nvcc,crt,cccl,nvvm,cudart,cublas,curand,nvrtc]==13.0.2"
  nvidia-cuda-nvcc==13.0.88     # bin/nvcc, ptxas, fatbinary, nvlink, cudafe++
  nvidia-nvvm==13.0.88          # nvvm/bin/cicc and libdevice (nvcc's front half)
  nvidia-cuda-crt==13.0.88      # include/crt/*.h: CUDA 13 moved these out of the runtime
  nvidia-cuda-cccl==13.0.85     # include/cccl (cuda/std, cub, thrust), which nvcc.profile adds
  nvidia-cuda-runtime==13.0.96  # cuda.h, cuda_runtime.h, cuda_fp16/bf16/fp8.h, libcudart.so.13
  nvidia-cublas==13.1.0.3       # libcublas.so.13, libcublasLt.so.13
  nvidia-curand==10.4.0.35      # libcurand.so.10
  nvidia-cuda-nvrtc==13.0.88    # libnvrtc.so.13
)

python_bin="${PYTHON:-python3}"
command -v "$python_bin" >/dev/null || { echo "error: $python_bin not found" >&2; exit 1; }
"$python_bin" -m pip --version >/dev/null 2>&1 || { echo "error: $python_bin has no pip" >&2; exit 1; }
command -v gcc >/dev/null || { echo "error: gcc not found (apt-get install gcc)" >&2; exit 1; }

root="$PWD/.cuda"
site="$root/site"        # the wheels' files, as pip installs them (nvidia/cu13/...)
toolkit="$root/toolkit"  # CUDA_HOME: a CUDA-toolkit-shaped view of $site/nvidia/cu13
mkdir -p "$root"

# 1. The wheels. `pip install --target` rather than a venv: nothing here is Python, and
#    the path then has no Python version in it. The stamp holds the pins, so a changed
#    pin reinstalls from scratch; an install that died half-way never leaves a stamp.
stamp="$site/.pins"
want="$(printf '%s\n' "${pins[@]}")"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ] || [ ! -x "$site/nvidia/cu13/bin/nvcc" ]; then
  rm -rf "$site" "$root/site.tmp" "$root/wheels.tmp"
  log "downloading the CUDA 13.0 wheels"
  # Downloaded first (only binary wheels, each pinned, no dependencies fetched beyond the
  # list) so the size can be told, then installed from that folder alone: the install's
  # resolver checks that the list is complete (nvcc needs nvvm, crt and the runtime) and
  # agrees with cuda-toolkit's pins.
  "$python_bin" -m pip download --quiet --disable-pip-version-check --no-deps \
    --only-binary=:all: -d "$root/wheels.tmp" "${pins[@]}"
  log "downloaded $(du -sh "$root/wheels.tmp" | cut -f1) of wheels"
  "$python_bin" -m pip install --quiet --disable-pip-version-check --root-user-action=ignore \
    --no-index --find-links "$root/wheels.tmp" --only-binary=:all: --no-compile \
    --target "$root/site.tmp" "${pins[@]}"
  rm -rf "$root/wheels.tmp"
  mv "$root/site.tmp" "$site"
  printf '%s\n' "$want" > "$stamp"
  log "installed $(du -sh "$site" | cut -f1) into .cuda/site"
fi
cu13="$site/nvidia/cu13"

# 2. The layout the build scripts expect. cudaforge (candle-kernels' build.rs) runs
#    $NVCC or the `nvcc` on PATH and takes bin/.. as the toolkit root; nvcc finds its
#    headers, cicc and libdevice from its own nvcc.profile (TOP = bin/..), which the wheels
#    already satisfy. cudarc's build.rs runs `nvcc --version` to pick its CUDA 13.0
#    bindings and adds $CUDA_HOME/lib and $CUDA_HOME/lib/stubs as link searches for
#    -lcuda -lnvrtc -lcurand -lcublas -lcublasLt (candle-kernels adds -lcudart). The
#    wheels ship only versioned files (libcublas.so.13), and `-lcublas` wants
#    libcublas.so, so lib/ is a folder of links: every file of the wheels' lib/ plus the
#    unversioned names. The linker records each library's SONAME (libcublas.so.13) as
#    NEEDED, which is what the device's torch wheels provide.
rm -rf "$toolkit"
mkdir -p "$toolkit/lib/stubs"
for part in bin include nvvm; do ln -s "../site/nvidia/cu13/$part" "$toolkit/$part"; done
for file in "$cu13"/lib/*; do ln -s "../../site/nvidia/cu13/lib/${file##*/}" "$toolkit/lib/"; done
for lib in cudart.so.13 cublas.so.13 cublasLt.so.13 curand.so.10 nvrtc.so.13; do
  [ -e "$toolkit/lib/lib$lib" ] || { echo "error: lib$lib missing from the wheels" >&2; exit 1; }
  ln -s "lib$lib" "$toolkit/lib/lib${lib%%.so.*}.so"
done
ln -s lib "$toolkit/lib64"  # the usual toolkit name; cudaforge derives a lib64 path

# 3. libcuda: the driver library is part of the NVIDIA driver, not of the toolkit, and
#    no NVIDIA wheel on PyPI ships it, not even as a link stub (the full toolkit's
#    lib64/stubs/libcuda.so is not packaged). cudarc links `-lcuda` (feature
#    dynamic-linking), so the link needs some libcuda.so that defines the driver API's
#    symbols. Like the toolkit's own stub, this one is made only for linking: every
#    function that CUDA 13.0's cuda.h declares (after the preprocessor has mapped cuFoo
#    to its exported name cuFoo_v2 etc.), each returning CUDA_ERROR_STUB_LIBRARY (34),
#    with SONAME libcuda.so.1 so that the binary asks for the driver's real library. It
#    lives in lib/stubs only, never on a run-time path, and is never shipped: on the GPU
#    machine the driver's /usr/lib/x86_64-linux-gnu/libcuda.so.1 is loaded instead.
stub_src="$toolkit/lib/stubs/libcuda-stub.c"
{
  echo "/* Link-time stub of libcuda.so.1, generated by scripts/setup-cuda.sh from cuda.h. */"
  gcc -E -P -x c "$cu13/include/cuda.h" -I "$cu13/include" \
    | tr '\n' ' ' | grep -oE '\bCUresult +cu[A-Za-z0-9_]+ *\(' \
    | sed -E 's/CUresult +(cu[A-Za-z0-9_]+) *\(/\1/' | sort -u \
    | while read -r name; do echo "int $name(void) { return 34; }"; done
} > "$stub_src"
count=$(grep -c 'return 34' "$stub_src")
[ "$count" -gt 400 ] || { echo "error: only $count driver functions found in cuda.h" >&2; exit 1; }
gcc -shared -fPIC -O1 -Wl,-soname,libcuda.so.1 -o "$toolkit/lib/stubs/libcuda.so" "$stub_src"

# 4. The environment for cargo.
cat > "$root/env.sh" <<EOF
# Source before \`cargo build --release --features cuda\` (written by scripts/setup-cuda.sh).
export CUDA_HOME="$toolkit"
export NVCC="$toolkit/bin/nvcc"
case ":\$PATH:" in *":$toolkit/bin:"*) ;; *) export PATH="$toolkit/bin:\$PATH" ;; esac
# For the C linker when something other than cudarc's link searches asks for -lcudart etc.
export LIBRARY_PATH="$toolkit/lib:$toolkit/lib/stubs\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
# No nvidia-smi here: cudaforge compiles candle's kernels (PTX and libmoe.a) for this
# compute capability only. 90 = H100 (nvcc gets compute_90a/sm_90a).
export CUDA_COMPUTE_CAP="\${CUDA_COMPUTE_CAP:-90}"
# cudaforge runs nvcc on half the cores by default (1 of 2 here), and candle-kernels'
# build script (about 15 min of nvcc on one core) is on the critical path of the build.
export CUDAFORGE_THREADS="\${CUDAFORGE_THREADS:-\$(nproc)}"
EOF

nvcc_version=$("$toolkit/bin/nvcc" --version | sed -n 's/.*release \([0-9.]*\), V\([0-9.]*\).*/\2/p')
[ "${nvcc_version%.*}" = "13.0" ] || { echo "error: nvcc is $nvcc_version, not 13.0.x" >&2; exit 1; }
log "CUDA $nvcc_version ready in .cuda/toolkit ($count driver functions in the libcuda link stub)"
log "next: source .cuda/env.sh && cargo build --release --locked --features cuda"
