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
# Exits 1 and lists the files that differ; files that hold wall-clock times or
# random ids by design are listed in SKIP below and compared by presence only,
# and JSON files are compared with each worktree's path replaced.
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,17p "$0"; exit 2; }
old=$1 new=$2 study=${3:-studies/demo.toml}
root=$(git rev-parse --show-toplevel)
work=${WORK:-$(mktemp -d)}
python=$root/.venv/bin/python
[ -x "$python" ] || { echo "no $python: run scripts/setup.sh first" >&2; exit 2; }
ext=$("$python" -c "import sysconfig; print(sysconfig.get_config_var('EXT_SUFFIX'))")
export MUJOCO_GL=${MUJOCO_GL:-egl} PVRKIT_PYTHON=$python
# Wall-clock times (timing.json), rerun recordings (a random recording id and
# wall-clock log times) and the evaluation log, whose rows arrive in the order
# the workers finish (episodes.parquet holds the same rows sorted).
SKIP='(/timing\.json|\.rrd|/episodes\.jsonl|/\.study-stage|/\.study\.lock)$'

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
        cd "$out"
        # JSON files name absolute paths (a run's cache): compared with the
        # worktree's own path written as <worktree>.
        find . -type f | LC_ALL=C sort | while read -r file; do
            if [[ $file =~ $SKIP ]]; then
                echo "present  $file"
            elif [[ $file == *.json ]]; then
                echo "$(sed "s|$dir|<worktree>|g" "$file" | sha256sum | cut -d' ' -f1)  $file"
            else
                sha256sum "$file"
            fi
        done >"$work/$label.sha256"
    )
}

run_at old "$old"
run_at new "$new"
if diff "$work/old.sha256" "$work/new.sha256" >"$work/differences"; then
    echo "identical: $(wc -l <"$work/new.sha256") files of $study ($work/new.sha256)"
else
    echo "outputs differ between $old and $new:" >&2
    cat "$work/differences" >&2
    exit 1
fi
