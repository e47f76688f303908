# Finds, on a GPU machine, the CUDA 13 libraries that a pvrkit built with `--features cuda`
# links against, in the NVIDIA wheels that PyTorch (cu130) installed, and puts their
# folder on LD_LIBRARY_PATH. Source it (bash), then call the function:
#
#   source scripts/cuda_libs.sh
#   cuda_libs ./pvrkit || exit 1     # sets LD_LIBRARY_PATH, reports each NEEDED library
#   ./pvrkit train --device cuda ...
#
# Why: the binary's NEEDED list is libcuda.so.1 (the driver's, found by the system loader)
# plus libcudart.so.13, libcublas.so.13, libcublasLt.so.13, libcurand.so.10 and
# libnvrtc.so.13 (the toolkit's), which no system folder holds there; PyTorch 2.11 cu130
# installs them through cuda-toolkit==13.0.2 as <site-packages>/nvidia/cu13/lib/. `nvidia`
# is a namespace package (no __init__.py), so Python's import system lists every
# site-packages folder that has one (a venv, --user and the system's alike).
#
# The Python that owns torch is ${PYTHON:-python3}. Needs nothing but bash, python3 and
# ldconfig (libc-bin); no readelf: the NEEDED entries are read by a few lines of Python.

cuda_libs() {
  local binary="${1:-}" python="${PYTHON:-python3}"
  if [ -z "$binary" ] || [ ! -f "$binary" ]; then
    echo "cuda_libs: usage: cuda_libs PATH/TO/pvrkit (no such file: '${binary}')" >&2
    return 2
  fi
  if ! command -v "$python" >/dev/null 2>&1; then
    echo "cuda_libs: $python not found (set PYTHON to the interpreter that has torch)" >&2
    return 1
  fi

  # Library folders of the NVIDIA wheels: nvidia/cu13/lib (CUDA 13 wheels), then the
  # CUDA 12 wheels' nvidia/<part>/lib, for every site-packages folder that has `nvidia`.
  local dirs
  dirs="$("$python" - <<'EOF'
import glob, importlib.util, os
spec = importlib.util.find_spec("nvidia")
for root in (list(spec.submodule_search_locations) if spec else []):
    for d in [os.path.join(root, "cu13", "lib")] + sorted(glob.glob(os.path.join(root, "*", "lib"))):
        if os.path.isdir(d) and glob.glob(os.path.join(d, "*.so*")):
            print(os.path.realpath(d))
EOF
)" || { echo "cuda_libs: $python failed to look for the nvidia packages" >&2; return 1; }
  if [ -z "$dirs" ]; then
    echo "cuda_libs: $python ($("$python" -c 'import sys; print(sys.prefix)' 2>/dev/null)) has" \
         "no nvidia/*/lib folder: install torch (cu130) or cuda-toolkit[cudart,cublas,curand,nvrtc]==13.0.2" >&2
    return 1
  fi

  # Prepend them (once each), keeping whatever LD_LIBRARY_PATH had.
  local dir path="${LD_LIBRARY_PATH:-}"
  while IFS= read -r dir; do
    case ":$path:" in *":$dir:"*) ;; *) path="$dir${path:+:$path}" ;; esac
  done < <(printf '%s\n' "$dirs" | tac)
  export LD_LIBRARY_PATH="$path"

  # The binary's NEEDED entries (ELF64 little-endian, read from its .dynamic section).
  local needed
  needed="$("$python" - "$binary" <<'EOF'
import struct, sys
data = open(sys.argv[1], "rb").read()
if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
    sys.exit(f"{sys.argv[1]} is not a 64-bit little-endian ELF file")
shoff, = struct.unpack_from("<Q", data, 0x28)
shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
for _name, kind, _flags, _addr, offset, size, link, _info, _align, _entsize in sections:
    if kind == 6:  # SHT_DYNAMIC; its sh_link is the string table
        strtab = sections[link][4]
        for at in range(offset, offset + size, 16):
            tag, value = struct.unpack_from("<qQ", data, at)
            if tag == 0:
                break
            if tag == 1:  # DT_NEEDED
                end = data.index(b"\0", strtab + value)
                print(data[strtab + value:end].decode())
EOF
)" || { echo "cuda_libs: could not read the NEEDED list of $binary" >&2; return 1; }

  # Where each one comes from: the first LD_LIBRARY_PATH folder that has it (the loader's
  # order), else the system's loader cache (the driver's libcuda.so.1, libc, libstdc++).
  local lib found missing=() cache
  cache="$( (ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null) | grep -F 'x86-64' )"
  while IFS= read -r lib; do
    found=""
    local IFS_old="$IFS"; IFS=:
    for dir in $LD_LIBRARY_PATH; do
      if [ -n "$dir" ] && [ -e "$dir/$lib" ]; then found="$dir"; break; fi
    done
    IFS="$IFS_old"
    if [ -z "$found" ]; then
      found="$(printf '%s\n' "$cache" | awk -v lib="$lib" '$1 == lib { print $NF; exit }')"
      [ -n "$found" ] && found="$(dirname "$found") (system)"
    fi
    if [ -n "$found" ]; then
      printf 'cuda_libs: %-20s %s\n' "$lib" "$found" >&2
    else
      printf 'cuda_libs: %-20s NOT FOUND\n' "$lib" >&2
      missing+=("$lib")
    fi
  done <<< "$needed"

  if [ ${#missing[@]} -gt 0 ]; then
    local hint=""
    case " ${missing[*]} " in *" libcuda.so.1 "*)
      hint=" (libcuda.so.1 is the NVIDIA driver's own library: is the driver installed, and is this a GPU machine?)" ;;
    esac
    echo "cuda_libs: $binary cannot start: missing ${missing[*]}${hint}; searched LD_LIBRARY_PATH=$LD_LIBRARY_PATH and the system loader cache" >&2
    return 1
  fi
  echo "cuda_libs: LD_LIBRARY_PATH=$LD_LIBRARY_PATH" >&2
}
