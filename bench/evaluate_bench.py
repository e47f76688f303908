"""Closed-loop evaluation throughput: episodes/s of `pvrkit evaluate`, and
where an episode's time goes (per step: render, act = encoder + augmentation +
MLP through pyo3, physics), from the log's per-episode timings.

    .venv/bin/python bench/evaluate_bench.py --runs out/demo/runs/random-resnet18 --episodes 4

Evaluates into a fresh temporary directory each time (nothing is skipped).
Not a test: the figures go to docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", required=True, help="run directories or directories of runs")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per run")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--pvrkit", default=str(ROOT / "target/release/pvrkit"))
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as out:
        started = time.perf_counter()
        subprocess.run(
            [args.pvrkit, "evaluate", "--runs", *args.runs, "--episodes", str(args.episodes),
             "--workers", str(args.workers), "--out", out],
            check=True,
            stdout=subprocess.DEVNULL,
            env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
        )
        wall = time.perf_counter() - started
        rows = [json.loads(line) for line in Path(out, "episodes.jsonl").read_text().splitlines()]

    steps = sum(row["steps"] for row in rows)
    totals = {key: sum(row["seconds"][key] for row in rows) for key in ("setup", "render", "act", "physics")}
    print(f"{len(rows)} episodes, {steps} steps, {args.workers} workers, {wall:.1f} s wall "
          f"(process start, policy loading and the Parquet/summary included)")
    print(f"episodes/s: {len(rows) / wall:.3f}   steps/s: {steps / wall:.1f}")
    print("per step, in a worker: " + ", ".join(
        f"{key} {1000 * totals[key] / steps:.2f} ms" for key in ("render", "act", "physics")))
    print(f"per episode, in a worker: setup (env, reset, GL) {totals['setup'] / len(rows):.2f} s")


if __name__ == "__main__":
    main()
