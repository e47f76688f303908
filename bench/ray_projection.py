#!/usr/bin/env python3
"""The paper's grid (studies/paper.toml, studies/video.toml) and studies/ct.toml projected onto
clusters, from the items the studies plan and per-item costs measured on this project's CPUs.

    python3 bench/ray_projection.py                              # rates of docs/BENCHMARKS.md
    python3 bench/ray_projection.py --cell out/cell/cell.json    # a measured full-size cell
    python3 bench/ray_projection.py --gpu gpu_check.json         # a GPU check's measured rates

The work is the studies' own: `pvrkit study status STUDY --json` lists every item with its size
(episodes to record, encode or evaluate, runs and steps to train) and what it needs, with the
encodes split into shards and the evaluations into episode ranges as each study file says.
Studies that share an archive and a cache store share those items: each is counted once.

Each item costs its size times a per-core rate. The rates come from the full-size cell when
--cell names one (bench/cell.sh: CPU seconds per frame recorded, per frame encoded and per
evaluated step for a ResNet-50 and a ViT-B/16, per MLP training step), else from the
micro-benchmarks of docs/BENCHMARKS.md; rates the cell cannot measure (the video PVRs, the CT)
come from the micro-benchmarks, scaled by the cell's ViT-B/16 where a cell is given. Every rate
is printed with its source.

Wall time on N nodes x C cores is at least CPU-hours / (N x C) and at least the longest chain
of items (each on one core, the Ray executor's default). On a GPU node the encoders' work
(encode items and the encoder's part of each rollout step) runs on its GPUs, the rest on its
CPUs; GPU rates are measured when --gpu gives a scripts/gpu_check.sh result, else estimated
from each model's FLOPs and an assumed f32 throughput (printed as such).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STUDIES = ["studies/paper.toml", "studies/video.toml", "studies/ct.toml"]
STAGES = ["record", "encode", "train", "evaluate"]

# PVR cost classes by id.
def pvr_class(pvr: str) -> str:
    for name in ("timesformer", "videomae", "vivit"):
        if pvr.startswith(name):
            return name
    if "resnet50" in pvr:
        return "resnet50"
    if "vitb" in pvr:
        return "vit_b"
    return pvr


# Micro-benchmark rates, per core (docs/BENCHMARKS.md; AMD EPYC, 2 threads halved).
MICRO = {
    "record_s_per_frame": (0.113, "BENCHMARKS Recording: recorder, default render, CPU s per frame"),
    "encode_frames_per_s": {
        "resnet50": (35.0 / 2, "BENCHMARKS Encoders: ResNet-50 224 px, 2 threads, halved"),
        "vit_b": (8.6 / 2, "BENCHMARKS Encoders: ViT-B/16 224 px, 2 threads, halved"),
        "timesformer": (0.561 / 2, "BENCHMARKS Encoders: TimeSformer clips/s, 2 threads, halved"),
        "videomae": (0.627 / 2, "BENCHMARKS Encoders: VideoMAE clips/s, 2 threads, halved"),
        "vivit": (0.238 / 2, "BENCHMARKS Encoders: ViViT clips/s, 2 threads, halved"),
    },
    "train_s_per_step": {
        "mlp": (5.43e-3, "BENCHMARKS Training the MLP: 1 seed, 1 thread, CPU ms per step"),
        "ct": (128 / 1000.0, "BENCHMARKS Training the CT: ~1,000 windows/s on 1 thread, 128 per step"),
        "mlp-chunk": (5.43e-3, "assumed the MLP's (not measured)"),
    },
    "eval_overhead_s_per_step": (
        (12.4 + 0.83 + 0.9) / 1000,
        "BENCHMARKS Evaluation: render + physics + policy and pyo3, per step on one core",
    ),
}
# GPU estimates: f32 FLOPs per feature (2 x multiply-adds) at an assumed sustained f32 rate.
GPU_FLOPS = {"resnet50": 8.2e9, "vit_b": 35.2e9}
GPU_ASSUMED_FLOPS_PER_S = 0.3 * 67e12  # 30% of an H100 SXM's 67 TFLOP/s f32 peak
GPU_CHECK_PVRS = {"mocov2-resnet50": "resnet50", "vc1-vitb16": "vit_b", "timesformer-k400": "timesformer",
                  "videomae-k400": "videomae", "vivit-k400": "vivit"}  # fmt: skip


def study_items(pvrkit: str, study: str) -> list[dict]:
    result = subprocess.run([pvrkit, "study", "status", study, "--json"], capture_output=True, text=True, cwd=ROOT)
    if result.returncode != 0:
        sys.exit(f"error: pvrkit study status {study} --json: {result.stderr.strip()}")
    return json.loads(result.stdout)["items"]


class Rates:
    """CPU seconds per unit of work on one core, each with its source."""

    def __init__(self, cell: dict | None, frames: float, eval_frames: float | None):
        self.sources: list[tuple[str, str]] = []
        self.frames = frames
        micro_encode = {k: v for k, (v, _) in MICRO["encode_frames_per_s"].items()}
        self.encode_s = {k: 1 / v for k, v in micro_encode.items()}
        self.train_s = {k: v for k, (v, _) in MICRO["train_s_per_step"].items()}
        self.record_s = MICRO["record_s_per_frame"][0]
        self.eval_overhead_s = MICRO["eval_overhead_s_per_step"][0]
        self.eval_s = {k: self.eval_overhead_s + s for k, s in self.encode_s.items()}
        self.eval_frames = eval_frames or frames
        source = {k: src for k, (_, src) in MICRO["encode_frames_per_s"].items()}
        eval_source = {k: "eval overhead + encode (micro-benchmarks)" for k in self.encode_s}
        train_source = {k: src for k, (_, src) in MICRO["train_s_per_step"].items()}
        record_source = MICRO["record_s_per_frame"][1]
        if cell:
            record_source, source, eval_source, train_source = self.from_cell(cell, source, eval_source, train_source)
        self.sources.append(("record, CPU s per frame", f"{self.record_s:.4f}  ({record_source})"))
        for k in self.encode_s:
            self.sources.append((f"encode {k}, CPU s per frame", f"{self.encode_s[k]:.4f}  ({source[k]})"))
        for k in self.train_s:
            self.sources.append((f"train {k}, CPU s per step", f"{self.train_s[k]:.5f}  ({train_source[k]})"))
        for k in self.eval_s:
            self.sources.append((f"evaluate {k}, CPU s per step", f"{self.eval_s[k]:.4f}  ({eval_source[k]})"))
        self.sources.append(("frames per recorded episode", f"{self.frames:.0f}"))
        self.sources.append(("steps per evaluated episode", f"{self.eval_frames:.0f}"))

    def from_cell(self, cell, source, eval_source, train_source):
        where = f"cell {cell['out']}, {cell['cpu']}"
        stages = cell["stages"]
        by_pvr = cell.get("stages_by_pvr", {})
        record_source = MICRO["record_s_per_frame"][1]
        if "record" in stages and cell.get("frames_recorded"):
            self.record_s = stages["record"]["cpu_s"] / cell["frames_recorded"]
            record_source = where
        measured_vit = None
        for pvr, encoded in cell.get("encode", {}).items():
            cost = by_pvr.get("encode", {}).get(pvr)
            if cost and encoded["steps"]:
                kind = pvr_class(pvr)
                if kind == "vit_b":
                    measured_vit = cost["cpu_s"] / encoded["steps"]
                self.encode_s[kind] = cost["cpu_s"] / encoded["steps"]
                source[kind] = f"{where}: {pvr}"
        if measured_vit is not None:
            micro_vit = 1 / MICRO["encode_frames_per_s"]["vit_b"][0]
            for kind in ("timesformer", "videomae", "vivit"):
                self.encode_s[kind] *= measured_vit / micro_vit
                source[kind] += ", scaled by the cell's ViT-B/16 over the micro-benchmark's"
        steps = cell.get("train_steps", 0)
        if "train" in stages and steps:
            self.train_s["mlp"] = stages["train"]["cpu_s"] / steps
            train_source["mlp"] = where
        overheads = []
        for pvr, roll in cell.get("rollouts", {}).items():
            cost = by_pvr.get("evaluate", {}).get(pvr)
            if cost and roll["steps"]:
                kind = pvr_class(pvr)
                self.eval_s[kind] = cost["cpu_s"] / roll["steps"]
                eval_source[kind] = f"{where}: {pvr}"
                overheads.append(self.eval_s[kind] - self.encode_s[kind])
        if overheads:
            self.eval_overhead_s = sum(overheads) / len(overheads)
            for kind in ("timesformer", "videomae", "vivit"):
                self.eval_s[kind] = self.eval_overhead_s + self.encode_s[kind]
                eval_source[kind] = "the cell's rollout overhead + its encode rate"
            steps = sum(r["steps"] for r in cell["rollouts"].values())
            episodes = sum(r["episodes"] for r in cell["rollouts"].values())
            self.eval_frames = steps / max(episodes, 1)
        return record_source, source, eval_source, train_source

    def item(self, item: dict) -> tuple[float, float]:
        """(CPU seconds, of which the encoder's) of one item on one core."""
        stage, total = item["stage"], item["progress"]["total"]
        kind = pvr_class(item["group"])
        if stage == "record":
            return total * self.frames * self.record_s, 0.0
        if stage == "encode":
            cost = total * self.frames * self.encode_s.get(kind, 0.0)
            return cost, cost
        if stage == "train":
            return total * item["steps"] * self.train_s.get(item["policy"], self.train_s["mlp"]), 0.0
        if stage == "evaluate" and item["group"] != "tables":
            steps = total * self.eval_frames
            return steps * self.eval_s.get(kind, self.eval_overhead_s), steps * self.encode_s.get(kind, 0.0)
        return 0.0, 0.0


def gpu_rates(gpu_check: Path | None, rates: Rates) -> tuple[dict[str, float], str]:
    """Features per second per GPU, by class."""
    if gpu_check:
        rows = json.loads(gpu_check.read_text())["rows"]
        measured = {}
        for row in rows:
            if row.get("check") == "speed" and row.get("dtype") == "f32" and row["what"] in GPU_CHECK_PVRS:
                kind = GPU_CHECK_PVRS[row["what"]]
                measured[kind] = max(measured.get(kind, 0.0), row["pvrkit_features_per_s"])
        return measured, f"measured ({gpu_check})"
    estimated = {kind: GPU_ASSUMED_FLOPS_PER_S / flops for kind, flops in GPU_FLOPS.items()}
    # The video PVRs: ViT-B/16's rate times their CPU cost ratio to it (the same blocks).
    for kind in ("timesformer", "videomae", "vivit"):
        estimated[kind] = estimated["vit_b"] * rates.encode_s["vit_b"] / rates.encode_s[kind]
    return estimated, "estimated: FLOPs per feature at 30% of an H100's 67 TFLOP/s f32 peak (assumed, not measured)"


def item_key(study: str, item: dict) -> str:
    """Recording and encoding are shared by every study of the same archive and cache store
    (the same outputs); everything else is the study's own."""
    if item["stage"] in ("record", "encode"):
        return f"{item['id']} -> {item['outputs'][0]}"
    return f"{study}: {item['id']}"


# How much faster a training runs on the cores it asks for (`cores` in the listing: the CT's
# two shards of 64 windows): BENCHMARKS "Training the CT", 1.88-1.91x from one thread to two.
SPEEDUP = {1: 1.0, 2: 1.88}


def longest_chain(items: dict[str, dict], cost: dict[str, float]) -> tuple[float, list[str]]:
    """The longest path through the items' needs, each item taking its CPU cost spread over the
    cores it asks for (one, or a training's `cores`)."""
    finish: dict[str, tuple[float, list[str]]] = {}
    for key, item in items.items():  # in dependency order
        before = max((finish[n] for n in item["needs"] if n in finish), default=(0.0, []), key=lambda f: f[0])
        cores = item.get("cores") or 1
        took = cost[key] / SPEEDUP.get(cores, 0.94 * cores)
        finish[key] = (before[0] + took, before[1] + [key])
    return max(finish.values(), key=lambda f: f[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cell", type=Path, help="bench/cell.sh's cell.json (measured per-item costs)")
    parser.add_argument("--gpu", type=Path, help="scripts/gpu_check.sh's gpu_check.json (measured GPU rates)")
    parser.add_argument("--frames", type=float, default=120.0, help="mean frames per recorded episode")
    parser.add_argument("--eval-frames", type=float, help="mean steps per evaluated episode [the cell's, else --frames]")
    parser.add_argument("--gpu-node-cores", type=int, default=64, help="CPU cores beside the 8 GPUs of a GPU node")
    parser.add_argument("--pvrkit", default=str(ROOT / "target/release/pvrkit"))
    parser.add_argument("--studies", nargs="+", default=STUDIES)
    args = parser.parse_args()
    cell = json.loads(args.cell.read_text()) if args.cell else None
    rates = Rates(cell, args.frames, args.eval_frames)

    # Every study's items, those shared (same archive and caches: same ids of record and encode
    # items) counted once, in the first study that lists them.
    items: dict[str, dict] = {}
    per_study: dict[str, dict[str, float]] = {}
    policies: dict[str, int] = {}
    for study in args.studies:
        needed: dict[str, str] = {}  # the study's item ids -> their keys
        hours = defaultdict(float)
        count = 0
        for item in study_items(args.pvrkit, study):
            key = item_key(study, item)
            item = dict(item, needs=[needed[n] for n in item["needs"]])
            needed[item["id"]] = key
            if item["stage"] == "train":
                count += item["progress"]["total"]
            if key in items:
                items[key]["studies"].add(study)
                continue
            items[key] = dict(item, studies={study})
            hours[item["stage"]] += rates.item(item)[0] / 3600
        per_study[study] = hours
        policies[study] = count
    print("Rates (CPU seconds on one core):\n")
    for what, value in rates.sources:
        print(f"- {what}: {value}")
    print("\n| stage (CPU-hours) | " + " | ".join(args.studies) + " | all |")
    print("|---|" + "---:|" * (len(args.studies) + 1))
    print("| policies | " + " | ".join(f"{policies[s]:,}" for s in args.studies) + f" | {sum(policies.values()):,} |")
    for stage in STAGES:
        row = [per_study[s].get(stage, 0.0) for s in args.studies]
        print(f"| {stage} | " + " | ".join(f"{h:,.0f}" for h in row) + f" | {sum(row):,.0f} |")
    totals = [sum(per_study[s].values()) for s in args.studies]
    print("| **total** | " + " | ".join(f"**{t:,.0f}**" for t in totals) + f" | **{sum(totals):,.0f}** |")
    encodes = defaultdict(set)
    for key, item in items.items():
        if item["stage"] == "encode":
            encodes[item["group"]].add(item["id"])
    shards = "/".join(map(str, sorted({len(ids) for ids in encodes.values()})))
    print(f"\n{len(items):,} items; each of {len(encodes)} PVRs' encode in {shards} shard item(s)")

    gpu, gpu_source = gpu_rates(args.gpu, rates)
    print("\n| studies | CPU-hours | longest chain (h) | wall h: 1 x 2 cores | 4 x 32 cores "
          f"| one node of 8 GPUs + {args.gpu_node_cores} cores |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|")
    paper_grid = [s for s in args.studies if Path(s).name in ("paper.toml", "video.toml")]
    sets = {"the paper's grid (" + " + ".join(paper_grid) + ")": paper_grid}
    sets.update({s: [s] for s in args.studies if s not in paper_grid})
    sets["all"] = args.studies
    chains = {}
    for name, studies in sets.items():
        chosen = {k: v for k, v in items.items() if v["studies"] & set(studies)}
        cost = {k: rates.item(v)[0] for k, v in chosen.items()}
        encoder = {k: rates.item(v)[1] for k, v in chosen.items()}
        # On a GPU node an item's encoder seconds become GPU seconds at the GPU's rate.
        on_gpu = {
            k: encoder[k] / rates.encode_s[pvr_class(v["group"])] / gpu.get(pvr_class(v["group"]), math.inf)
            for k, v in chosen.items()
            if encoder[k] > 0
        }
        total = sum(cost.values()) / 3600
        chain, path = longest_chain(chosen, cost)
        gpu_chain, _ = longest_chain(chosen, {k: cost[k] - encoder[k] + on_gpu.get(k, 0.0) for k in chosen})
        gpu_node = max(
            sum(on_gpu.values()) / 3600 / 8,
            (sum(cost.values()) - sum(encoder.values())) / 3600 / args.gpu_node_cores,
            gpu_chain / 3600,
        )
        walls = [max(total / (nodes * cores), chain / 3600) for nodes, cores in [(1, 2), (4, 32)]]
        print(f"| {name} | {total:,.0f} | {chain / 3600:.1f} | {walls[0]:,.0f} | {walls[1]:,.1f} | {gpu_node:,.1f} |")
        chains[name] = (chain, path, cost)
    print(f"\nGPU node: {gpu_source}; features/s per GPU: " + ", ".join(f"{k} {v:,.0f}" for k, v in sorted(gpu.items())))
    for name, (chain, path, cost) in chains.items():
        print(f"\nlongest chain of {name}: {chain / 3600:.1f} h (CPU-hours of each item on it)")
        for key in path:
            if cost[key] > 0:
                print(f"  {cost[key] / 3600:7.2f} h  {key.split(' -> ')[0]}")


if __name__ == "__main__":
    main()
