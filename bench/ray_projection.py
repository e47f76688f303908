#!/usr/bin/env python3
"""The paper's grid (studies/paper.toml and studies/video.toml) projected from pvrkit's
measured per-item costs (docs/BENCHMARKS.md) onto N nodes of C cores under the Ray executor.

    python3 bench/ray_projection.py              # the table of docs/BENCHMARKS.md and the README
    python3 bench/ray_projection.py --frames 150 # another mean episode length

Every item of the grid is independent of the others but for its own chain (encode → train →
evaluate), so a cluster of N x C cores runs the grid in about CPU-hours / (N x C), and never in
less than one chain. Costs are per core: the 2-core figures of BENCHMARKS.md halved where both
cores worked on one item. No GPU figure exists yet, so there is no GPU column.
"""

from __future__ import annotations

import argparse

# The grid: 10 tasks x (25 train + 25 test) episodes; per PVR 10 tasks x its augmentations x
# 5 seeds MLP policies of 80 000 steps; 50 evaluation episodes each.
TASKS, EPISODES_PER_TASK, SEEDS = 10, 50, 5
TRAIN_STEPS, EVAL_EPISODES = 80_000, 50
# The PVRs by encoder cost class, (count, augmentations): studies/paper.toml's Table I PVRs,
# the ResNet-50s (incl. R3M, VIP, VFS) and the ViT-B/16s (incl. CLIP and DINOv2's B/14), with
# none / FLARE / TE; studies/video.toml's three video PVRs with none and TE (its ViT-B/16 is
# the main study's cache, and trains nothing).
STUDIES = {
    "studies/paper.toml": {"resnet50": (7, 3), "vit_b": (7, 3)},
    "studies/video.toml": {"timesformer": (1, 2), "videomae": (1, 2), "vivit": (1, 2)},
}
PVRS = {kind: shape for study in STUDIES.values() for kind, shape in study.items()}
# Features per second per core at 224x224 (BENCHMARKS "Encoders": 2 threads, halved): images
# for the image PVRs, clips (one per step: its N_f-frame buffer) for the video PVRs.
IMAGES_PER_CORE_S = {
    "resnet50": 35.0 / 2,
    "vit_b": 8.6 / 2,
    "timesformer": 0.561 / 2,
    "videomae": 0.627 / 2,
    "vivit": 0.238 / 2,
}
# Training: CPU ms per step, 1 seed on 1 thread (BENCHMARKS "Training", pvrkit column).
TRAIN_MS_PER_STEP = 5.43
# Evaluation, per step in a worker on one core (BENCHMARKS "Evaluation"): rendering + physics +
# the policy's MLP and pyo3 around the encoder; the encoder per frame from the rates above.
EVAL_STEP_OVERHEAD_MS = 12.4 + 0.83 + 0.9


def cpu_hours(frames: float, pvrs: dict[str, tuple[int, int]] = PVRS) -> dict[str, float]:
    encode = sum(count * TASKS * EPISODES_PER_TASK * frames / IMAGES_PER_CORE_S[kind] for kind, (count, _) in pvrs.items())
    policies = sum(count * TASKS * augmentations * SEEDS for count, augmentations in pvrs.values())
    train = policies * TRAIN_STEPS * TRAIN_MS_PER_STEP / 1000
    evaluate = sum(
        count * TASKS * augmentations * SEEDS * EVAL_EPISODES * frames * (EVAL_STEP_OVERHEAD_MS / 1000 + 1 / IMAGES_PER_CORE_S[kind])
        for kind, (count, augmentations) in pvrs.items()
    )
    return {"encode": encode / 3600, "train": train / 3600, "evaluate": evaluate / 3600}


def policies_of(pvrs: dict[str, tuple[int, int]]) -> int:
    return sum(count * TASKS * augmentations * SEEDS for count, augmentations in pvrs.values())


def longest_chain_hours(frames: float, kind: str = "vivit") -> float:
    """One PVR's encode (one work item), then one policy's training and its evaluation, on one
    core each; the slowest PVR's (ViViT's) is the longest."""
    encode = TASKS * EPISODES_PER_TASK * frames / IMAGES_PER_CORE_S[kind]
    train = TRAIN_STEPS * TRAIN_MS_PER_STEP / 1000
    evaluate = EVAL_EPISODES * frames * (EVAL_STEP_OVERHEAD_MS / 1000 + 1 / IMAGES_PER_CORE_S[kind])
    return (encode + train + evaluate) / 3600


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=float, default=120.0, help="mean frames per episode (MetaWorld's budget is 175)")
    args = parser.parse_args()
    hours = cpu_hours(args.frames)
    total = sum(hours.values())
    chain = longest_chain_hours(args.frames)
    print(f"paper grid: {policies_of(PVRS)} policies, {args.frames:.0f} frames per episode on average\n")
    print("| stage | " + " | ".join(STUDIES) + " | all |")
    print("|---|" + "---:|" * (len(STUDIES) + 1))
    per_study = {study: cpu_hours(args.frames, pvrs) for study, pvrs in STUDIES.items()}
    print("| policies | " + " | ".join(f"{policies_of(p):,}" for p in STUDIES.values()) + f" | {policies_of(PVRS):,} |")
    for stage, value in hours.items():
        print(f"| {stage} | " + " | ".join(f"{h[stage]:,.0f}" for h in per_study.values()) + f" | {value:,.0f} |")
    print("| **total** | " + " | ".join(f"**{sum(h.values()):,.0f}**" for h in per_study.values()) + f" | **{total:,.0f}** |\n")
    print(f"longest chain (ViViT's encode, one policy's training and evaluation): {chain:.1f} h\n")
    print("| nodes x cores | wall hours (CPU-hours / cores, at least the longest chain) |")
    print("|---|---:|")
    for nodes, cores in [(1, 2), (1, 32), (4, 32), (8, 64), (32, 64)]:
        print(f"| {nodes} x {cores} | {max(total / (nodes * cores), chain):,.1f} |")


if __name__ == "__main__":
    main()
