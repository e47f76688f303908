#!/usr/bin/env bash
# One-time, idempotent set-up on a fresh Debian machine (as root or with sudo):
# the apt packages for headless MuJoCo, the Python virtual environment `.venv/`
# with pinned dependencies and pvrkit's Python package, and the release build of
# the `pvrkit` binary, installed into `.venv/bin/` so that
# `. .venv/bin/activate` gives a user everything.
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\033[1m[setup]\033[0m %s\n' "$*" >&2; }

# 1. System packages: Mesa's EGL for headless rendering, a C compiler for -sys crates,
# OpenBLAS for the encoders' large matmuls (loaded at run time; src/sgemm.rs).
apt_packages=(libegl1 libegl-mesa0 libgl1 python3-venv gcc pkg-config libopenblas0-pthread)
missing=()
for package in "${apt_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  log "installing ${missing[*]}"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# 2. Python: the simulator side (MetaWorld, MuJoCo) and the MCAP tools, pinned.
python_bin="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $($python_bin --version)"
  "$python_bin" -m venv .venv
fi
stamp=.venv/.pvrkit-requirements
want="$(cat python/requirements.txt python/requirements-dev.txt python/requirements-ray.txt python/collect/pyproject.toml | sha256sum)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log "installing Python dependencies"
  .venv/bin/pip install -q --disable-pip-version-check -r python/requirements.txt -r python/requirements-dev.txt \
    -r python/requirements-ray.txt
  .venv/bin/pip install -q --disable-pip-version-check --no-deps -e python/collect
  echo "$want" > "$stamp"
fi

# 3. Rust: the release build of the binary, installed next to the venv's python,
#    and the `pvrkit` Python module (the policy for closed-loop evaluation). Both
#    are plain cargo builds into the same target/ and profile, so the module's
#    build reuses every compiled dependency of the binary's and compiles only
#    pyo3, numpy and pvrkit itself (Cargo.toml keeps the shared crates' features
#    the same with and without `python`); `cargo test --release` then reuses
#    them too. maturin (pyproject.toml) still builds wheels for distribution.
if ! command -v cargo >/dev/null 2>&1; then
  echo "error: cargo not found; install Rust (https://rustup.rs) first" >&2
  exit 1
fi
log "building pvrkit (release)"
cargo build --release --locked --quiet
install -m 755 target/release/pvrkit .venv/bin/pvrkit
log "building the pvrkit Python module (release)"
# pyo3 reads the interpreter to build for from PYO3_PYTHON, and links no
# libpython when PYO3_BUILD_EXTENSION_MODULE is set (what maturin does).
PYO3_PYTHON="$PWD/.venv/bin/python" PYO3_BUILD_EXTENSION_MODULE=1 \
  cargo rustc --release --locked --quiet --lib --features python --crate-type cdylib
site_packages="$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["platlib"])')"
ext_suffix="$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_config_var("EXT_SUFFIX"))')"
# An earlier `maturin develop` installed a package directory that would shadow the module.
rm -rf "$site_packages/pvrkit" "$site_packages"/pvrkit-*.dist-info
install -m 755 target/release/libpvrkit.so "$site_packages/pvrkit$ext_suffix"
log "ready: . .venv/bin/activate, then pvrkit --help"
