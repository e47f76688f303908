#!/usr/bin/env bash
# Runs a study (default: the README's demo, studies/demo.toml) at two
# revisions and compares every output file byte for byte: the check that a
# refactor changed no cache, weights file, evaluation or report.
#
#   bash scripts/check_same_outputs.sh OLD_REV NEW_REV [STUDY]
#
# STUDY is a path inside each worktree (each revision's own file), or an
# absolute path: that one file, copied into each worktree's studies/ (for a
# study file that changed between the revisions, e.g. the old demo.toml).
# Each revision is checked out in a worktree under $WORK (default: a new
# temporary directory), built there (binary and Python module, reusing this
# checkout's compiled dependencies), and runs the study with its own binary,
# its own pvrkit module and its own Python collector, on this checkout's venv.
# Exits 1 and lists the files that differ (scripts/compare_outputs.py: the
# archive's random identity and the cache directories named by it mapped, files
# of wall-clock times and random ids left out, evaluation logs compared as rows).
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,17p "$0"; exit 2; }
old=$1 new=$2 study=${3:-studies/demo.toml}
root=$(git rev-parse --show-toplevel)
work=${WORK:-$(mktemp -d)}
python=$root/.venv/bin/python
[ -x "$python" ] || { echo "no $python: run scripts/setup.sh first" >&2; exit 2; }
ext=$("$python" -c "import sysconfig; print(sysconfig.get_config_var('EXT_SUFFIX'))")
export MUJOCO_GL=${MUJOCO_GL:-egl} PVRKIT_PYTHON=$python

run_at() { # label rev
    local label=$1 rev=$2 dir=$work/$1
    echo "== $label: $rev ($(git -C "$root" rev-parse --short "$rev"))" >&2
    if [ -d "$dir" ]; then
        git -C "$dir" checkout --quiet --detach "$rev"
    else
        git -C "$root" worktree add --force --detach "$dir" "$rev" >/dev/null
    fi
    [ -d "$dir/target" ] || cp -a "$root/target" "$dir/target"
    (
        cd "$dir"
        cargo build --release --locked --quiet
        PYO3_PYTHON=$python PYO3_BUILD_EXTENSION_MODULE=1 \
            cargo rustc --release --locked --quiet --lib --features python --crate-type cdylib
        mkdir -p pymodule
        cp target/release/libpvrkit.so "pymodule/pvrkit$ext"
        local started=$SECONDS
        if [[ $study = /* ]]; then
            cp "$study" studies/.check-same-outputs.toml
            study=studies/.check-same-outputs.toml
        fi
        PYTHONPATH=$dir/pymodule:$dir/python/collect target/release/pvrkit study run "$study" \
            >"$work/$label.log" 2>&1 || { tail -20 "$work/$label.log" >&2; exit 1; }
        echo "   study ran in $((SECONDS - started)) s (log: $work/$label.log)" >&2
        out=$(target/release/pvrkit study status "$study" | sed -n '1s/.* -> //p')
        ln -sfn "$(cd "$out" && pwd)" "$work/$label.out"
    )
}

run_at old "$old"
run_at new "$new"
"$python" "$root/scripts/compare_outputs.py" "$work/old.out" "$work/new.out" "$work/old" "$work/new"
