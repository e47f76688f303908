#!/usr/bin/env python3
"""Images/s of ResNet-50 and ViT-B/16 at 224x224, batch 32, CPU: PyTorch
(torchvision / timm, eval, no_grad) and pvrkit (candle), in one run on one machine.

    cargo build --release --example encoders_bench
    /work/torch-venv/bin/python bench/encoders_bench.py [--batch 32] [--iters 3]

Needs a Python with torch, torchvision and timm (not the project's .venv).
Both sides use every core (torch's intra-op threads, rayon's pool) and random
input; weights don't affect speed. Prints a Markdown table for docs/BENCHMARKS.md.
"""

import argparse
import json
import os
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
    parser.add_argument("--binary", default=os.path.join("target", "release", "examples", "encoders_bench"))
    args = parser.parse_args()

    import timm
    import torchvision

    builders = {
        "resnet50": lambda: torchvision.models.resnet50().eval(),
        "vitb16": lambda: timm.create_model("vit_base_patch16_224", num_classes=0).eval(),
    }
    rows = []
    for name, build in builders.items():
        ours = json.loads(subprocess.check_output([args.binary, name, str(args.batch), str(args.iters)]).decode())
        theirs = torch_images_per_s(build(), args.batch, args.iters)
        rows.append((name, theirs, ours["images_per_s"]))
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), batch {args.batch}, {args.iters} timed iterations after a warm-up\n")
    print("| model | PyTorch img/s | pvrkit img/s | ratio |")
    print("| --- | ---: | ---: | ---: |")
    for name, theirs, ours in rows:
        print(f"| {name} | {theirs:.2f} | {ours:.2f} | {ours / theirs:.2f}x |")


if __name__ == "__main__":
    main()
