#!/usr/bin/env python3
"""Images/s of ResNet-50 and ViT-B/16 at 224x224, batch 32, CPU: PyTorch
(torchvision / timm, eval, no_grad) and pvrkit (candle), in one run on one machine.

    cargo build --release --example encoders_bench
    /work/torch-venv/bin/python bench/encoders_bench.py [--batch 32] [--iters 3]

Needs a Python with torch, torchvision and timm (not the project's .venv).
Both sides use every core (torch's intra-op threads, rayon's pool) and random
input; weights don't affect speed. `--threads N` pins both sides to N threads
(torch.set_num_threads, RAYON_NUM_THREADS): on a machine shared with other jobs,
`--threads 1` compares per-core speed without torch's OpenMP threads waiting
on each other. `--repeat R` runs the whole comparison R times and also prints
the median ratio. Prints Markdown tables for docs/BENCHMARKS.md.
"""

import argparse
import json
import os
import statistics
import subprocess
import time

import torch


def torch_images_per_s(model, batch, iters):
    x = torch.randn(batch, 3, 224, 224)
    with torch.no_grad():
        model(x)  # warm-up
        start = time.perf_counter()
        for _ in range(iters):
            model(x)
        secs = time.perf_counter() - start
    return batch * iters / secs


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="threads per side (0: all cores)")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--binary", default=os.path.join("target", "release", "examples", "encoders_bench"))
    args = parser.parse_args()

    import timm
    import torchvision

    builders = {
        "resnet50": lambda: torchvision.models.resnet50().eval(),
        "vitb16": lambda: timm.create_model("vit_base_patch16_224", num_classes=0).eval(),
    }
    env = dict(os.environ)
    if args.threads:
        torch.set_num_threads(args.threads)
        env["RAYON_NUM_THREADS"] = str(args.threads)
    ratios = {name: [] for name in builders}
    for run in range(args.repeat):
        rows = []
        for name, build in builders.items():
            load = os.getloadavg()[0]
            out = subprocess.check_output([args.binary, name, str(args.batch), str(args.iters)], env=env)
            ours = json.loads(out.decode())
            theirs = torch_images_per_s(build(), args.batch, args.iters)
            rows.append((name, theirs, ours["images_per_s"], load))
            ratios[name].append(ours["images_per_s"] / theirs)
        print(f"torch {torch.__version__} ({torch.get_num_threads()} threads, pvrkit {ours['rayon_threads']}), batch {args.batch}, {args.iters} timed iterations after a warm-up, run {run + 1}/{args.repeat}\n")
        print("| model | PyTorch img/s | pvrkit img/s | ratio | 1-min load before |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for name, theirs, ours, load in rows:
            print(f"| {name} | {theirs:.2f} | {ours:.2f} | {ours / theirs:.2f}x | {load:.1f} |")
        print(flush=True)
    if args.repeat > 1:
        for name, r in ratios.items():
            print(f"{name}: median ratio {statistics.median(r):.2f}x over {len(r)} runs (min {min(r):.2f}x, max {max(r):.2f}x)")


if __name__ == "__main__":
    main()
