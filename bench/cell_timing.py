#!/usr/bin/env python3
"""A study's cost per stage, from what `pvrkit study run` recorded while it ran.

    python3 bench/cell_timing.py OUT [--json cell.json]

OUT is a study's output directory. Read from it:
  timing/items/**.json   every call of the study's runner: wall and CPU time (pvrkit's own
                         and its Python workers'), the machine (study::timing)
  timing/encode/*.json   the encoders' inference time and steps (per shard when sharded)
  runs/**/run.json       each trained run's steps
  eval/**/*.jsonl        each evaluated episode's steps and per-step wall time by concern:
                         render, physics, act (of which encode: the PVR encoder)
and, for recording's frames, `pvrkit archive info --json` of the study's archive.

Prints a Markdown table per stage (items, wall s, CPU s, CPU/wall, the stage's rate) and the
per-step split of the rollouts; --json writes the same numbers for bench/ray_projection.py
(`--cell`). Nothing is estimated here: a stage that did not run has no row.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as error:
        sys.exit(f"error: {path}: {error}")


def item_records(out: Path) -> list[dict]:
    return [read_json(p) for p in sorted((out / "timing" / "items").rglob("*.json"))]


def new_cost() -> dict:
    return {"calls": 0, "items": 0, "wall_s": 0.0, "cpu_s": 0.0, "failed": 0}


def add(cost: dict, record: dict) -> None:
    cost["calls"] += 1
    cost["items"] += len(record["items"])
    cost["wall_s"] += record["wall_seconds"]
    cost["cpu_s"] += record["cpu_seconds"] + record["children_cpu_seconds"]
    cost["failed"] += 0 if record["ok"] else 1


def pvr_of(item_id: str) -> str | None:
    """The PVR an item works for: `encode/<pvr>/…`, `train/<pvr>/…`, `evaluate/<pvr>/…`."""
    parts = item_id.split("/")
    if parts[0] in ("encode", "probe", "train", "evaluate") and len(parts) > 1 and parts[1] != "tables":
        return parts[1]
    return None


def stage_costs(records: list[dict]) -> tuple[dict[str, dict], dict[str, dict[str, dict]]]:
    """Per stage, and per stage and PVR (the calls of one PVR's items)."""
    stages: dict[str, dict] = defaultdict(new_cost)
    by_pvr: dict[str, dict[str, dict]] = defaultdict(lambda: defaultdict(new_cost))
    for record in records:
        add(stages[record["stage"]], record)
        pvr = pvr_of(record["items"][0])
        if pvr is not None:
            add(by_pvr[record["stage"]][pvr], record)
    return dict(stages), {stage: dict(pvrs) for stage, pvrs in by_pvr.items()}


def encode_rates(out: Path) -> dict[str, dict]:
    """Per PVR: steps encoded and seconds in the encoder's forward passes (shards summed)."""
    pvrs: dict[str, dict] = defaultdict(lambda: {"steps": 0, "encoder_s": 0.0})
    for path in sorted((out / "timing" / "encode").glob("*.json")):
        timing = read_json(path)
        pvrs[timing["pvr"]]["steps"] += timing["steps"]
        pvrs[timing["pvr"]]["encoder_s"] += timing["encoder_seconds"]
    return dict(pvrs)


def trained_steps(out: Path) -> int:
    return sum(read_json(p)["hyperparameters"]["steps"] for p in (out / "runs").rglob("run.json"))


def rollouts(out: Path) -> dict[str, dict]:
    """Per PVR: episodes, steps and the summed wall seconds by concern."""
    pvrs: dict[str, dict] = defaultdict(lambda: {"episodes": 0, "steps": 0, "seconds": defaultdict(float)})
    for log in sorted((out / "eval").rglob("*.jsonl")):
        for line in log.read_text().splitlines():
            if not line.strip():
                continue
            row = json.loads(line)
            pvr = pvrs[row["pvr"]]
            pvr["episodes"] += 1
            pvr["steps"] += row["steps"]
            for concern, seconds in row.get("seconds", {}).items():
                pvr["seconds"][concern] += seconds
    return dict(pvrs)


def recorded_frames(out: Path, pvrkit: str) -> int | None:
    """The frames of the study's archive (`pvrkit archive info --json`)."""
    study = out / "study.json"
    if not study.is_file():
        return None
    archive = Path(read_json(study)["archive"])
    archive = archive if archive.is_absolute() else out / archive
    with tempfile.TemporaryDirectory() as scratch:
        table = Path(scratch) / "info.json"
        done = subprocess.run([pvrkit, "archive", "info", str(archive), "--json", str(table)], capture_output=True)
        if done.returncode != 0:
            return None
        return sum(split["frames"] for split in read_json(table)["splits"])


def cell(out: Path, pvrkit: str) -> dict:
    records = item_records(out)
    if not records:
        sys.exit(f"error: {out}/timing/items holds no record (run the study with this pvrkit first)")
    first = records[0]
    stages, by_pvr = stage_costs(records)
    return {
        "out": str(out),
        "host": first["host"],
        "cpu": first["cpu"],
        "cores": first["cores"],
        "pvrkit_version": first["pvrkit_version"],
        "stages": stages,
        "stages_by_pvr": by_pvr,
        "frames_recorded": recorded_frames(out, pvrkit),
        "encode": encode_rates(out),
        "train_steps": trained_steps(out) if (out / "runs").is_dir() else 0,
        "rollouts": rollouts(out) if (out / "eval").is_dir() else {},
    }


def print_tables(numbers: dict) -> None:
    stages = numbers["stages"]
    print(f"{numbers['out']}: {numbers['host']}, {numbers['cpu']}, {numbers['cores']} cores\n")
    print("| stage | items (calls) | wall s | CPU s | CPU / wall | rate |")
    print("|---|---:|---:|---:|---:|---|")
    for stage, cost in stages.items():
        rate = ""
        wall = cost["wall_s"] or float("nan")
        if stage == "record" and numbers["frames_recorded"]:
            rate = f"{numbers['frames_recorded'] / wall:.1f} frames/s ({numbers['frames_recorded']} frames)"
        elif stage == "encode" and numbers["encode"]:
            steps = sum(p["steps"] for p in numbers["encode"].values())
            rate = f"{steps / wall:.1f} frames/s ({steps} frames, all PVRs)"
        elif stage == "train" and numbers["train_steps"]:
            rate = f"{numbers['train_steps'] / wall:.1f} steps/s ({numbers['train_steps']} steps)"
        elif stage == "evaluate" and numbers["rollouts"]:
            steps = sum(p["steps"] for p in numbers["rollouts"].values())
            episodes = sum(p["episodes"] for p in numbers["rollouts"].values())
            rate = f"{steps / wall:.1f} steps/s ({episodes} episodes, {steps} steps)"
        failed = f", {cost['failed']} failed" if cost["failed"] else ""
        print(
            f"| {stage} | {cost['items']} ({cost['calls']}{failed}) | {cost['wall_s']:.1f} | {cost['cpu_s']:.1f} | "
            f"{cost['cpu_s'] / wall:.2f} | {rate} |"
        )
    if numbers["encode"]:
        encodes = numbers["stages_by_pvr"].get("encode", {})
        print("\n| PVR | frames encoded | encode items | wall s | CPU s | CPU ms per frame | frames/s in the encoder |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for pvr, rate in numbers["encode"].items():
            cost = encodes.get(pvr, new_cost())
            print(
                f"| {pvr} | {rate['steps']} | {cost['items']} | {cost['wall_s']:.1f} | {cost['cpu_s']:.1f} | "
                f"{1000 * cost['cpu_s'] / max(rate['steps'], 1):.1f} | {rate['steps'] / max(rate['encoder_s'], 1e-9):.2f} |"
            )
    if numbers["rollouts"]:
        evaluations = numbers["stages_by_pvr"].get("evaluate", {})
        print("\n| PVR | episodes | steps | CPU ms/step | ms/step: render | physics | encode | act (policy, pyo3) | setup s/episode |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        for pvr, roll in numbers["rollouts"].items():
            cpu = evaluations.get(pvr, new_cost())["cpu_s"]
            seconds, steps = roll["seconds"], max(roll["steps"], 1)
            per_step = lambda key: 1000 * seconds.get(key, 0.0) / steps  # noqa: E731
            encode = f"{per_step('encode'):.1f}" if "encode" in seconds else "—"
            policy = per_step("act") - per_step("encode")
            print(
                f"| {pvr} | {roll['episodes']} | {roll['steps']} | {1000 * cpu / steps:.1f} | {per_step('render'):.1f} | {per_step('physics'):.1f} | "
                f"{encode} | {policy:.1f} | {seconds.get('setup', 0.0) / max(roll['episodes'], 1):.2f} |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="the study's output directory")
    parser.add_argument("--pvrkit", default=str(Path(__file__).resolve().parent.parent / "target/release/pvrkit"))
    parser.add_argument("--json", type=Path, help="also write the numbers here (for ray_projection.py --cell)")
    args = parser.parse_args()
    numbers = cell(args.out, args.pvrkit)
    print_tables(numbers)
    if args.json:
        args.json.write_text(json.dumps(numbers, indent=2) + "\n")


if __name__ == "__main__":
    main()
