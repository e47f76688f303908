#!/usr/bin/env python3
"""Images/s of ResNet-50 and ViT-B/16 at 224x224, batch 32, CPU: PyTorch
(torchvision / timm, eval, no_grad) and pvrkit (candle), in one run on one machine;
with `--models timesformer,videomae,vivit,vitb16` the video PVRs' clips/s
against Hugging Face transformers and T_p, seconds per step (one clip per step),
against ViT-B/16's as in the paper's Table III.

    cargo build --release --example encoders_bench
    /work/torch-venv/bin/python bench/encoders_bench.py [--batch 32] [--iters 3]
    /work/torch-venv/bin/python bench/encoders_bench.py --models timesformer,videomae,vivit,vitb16 --batch 1 --iters 2

Needs a Python with torch, torchvision, timm and transformers (not the project's .venv).
Both sides use every core (torch's intra-op threads, rayon's pool) and random
input; weights don't affect speed. `--threads N` pins both sides to N threads
(torch.set_num_threads, RAYON_NUM_THREADS): on a machine shared with other jobs,
`--threads 1` compares per-core speed without torch's OpenMP threads waiting
on each other. `--repeat R` runs the whole comparison R times and also prints
the median ratio. Prints Markdown tables for docs/BENCHMARKS.md.

pvrkit's large matmuls run on OpenBLAS where the machine has it (its header line
names the library); `PVRKIT_SGEMM=gemm python bench/encoders_bench.py …` times
the gemm-crate build of the same binary against the same PyTorch.

`--peak` (with vitb16 among the models) also times torch's sgemm (MKL/oneDNN) on
ViT-B/16's four linear layers at the same batch and threads, and prints how many
GFLOP/s each side's ViT-B/16 sustains end to end against that rate (a ViT-B/16
is ~97% matmuls, so an f32 implementation cannot sustain much more than it).
"""

import argparse
import json
import os
import statistics
import subprocess
import time

import torch


def torch_images_per_s(model, batch, iters, frames=1):
    x = torch.randn(batch, 3, 224, 224) if frames == 1 else torch.randn(batch, frames, 3, 224, 224)
    with torch.no_grad():
        model(x)  # warm-up
        start = time.perf_counter()
        for _ in range(iters):
            model(x)
        secs = time.perf_counter() - start
    return batch * iters / secs


VIT_TOKENS, VIT_DIM, VIT_LAYERS = 197, 768, 12


def vit_b16_flop_per_image():
    """Multiply-adds × 2 of ViT-B/16 at 224x224: patch embedding, 12 layers (qkv,
    proj, MLP 4x, attention's two products)."""
    t, d = VIT_TOKENS, VIT_DIM
    linears = 2 * t * (d * 3 * d + d * d + 2 * d * 4 * d)
    attention = 2 * 2 * t * t * d
    return 2 * (t - 1) * 3 * 16 * 16 * d + VIT_LAYERS * (linears + attention)


def vit_b16_sgemm_peak(batch, seconds=1.0):
    """GFLOP/s of torch's sgemm on ViT-B/16's linear layers (rows = batch × 197)."""
    m, d = batch * VIT_TOKENS, VIT_DIM
    shapes = [(d, 3 * d), (d, d), (d, 4 * d), (4 * d, d)]
    xs = [torch.randn(m, k) for k, _ in shapes]
    ws = [torch.randn(k, n) for k, n in shapes]
    flop = sum(2 * m * k * n for k, n in shapes)
    with torch.no_grad():
        for x, w in zip(xs, ws):
            x @ w
        start, rounds = time.perf_counter(), 0
        while time.perf_counter() - start < seconds:
            for x, w in zip(xs, ws):
                x @ w
            rounds += 1
        return flop * rounds / (time.perf_counter() - start) / 1e9


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="threads per side (0: all cores)")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--models", default="resnet50,vitb16", help="resnet50, vitb16, timesformer, videomae, vivit")
    parser.add_argument("--peak", action="store_true", help="also ViT-B/16's GFLOP/s against torch's sgemm on its shapes")
    parser.add_argument("--binary", default=os.path.join("target", "release", "examples", "encoders_bench"))
    args = parser.parse_args()

    import timm
    import torchvision

    def hf(model, config):
        """A transformers video backbone at its Kinetics-400 defaults, called on a tensor."""
        net = model(config()).eval()
        return lambda x: net(pixel_values=x).last_hidden_state

    def video(name):
        import transformers as t

        return {
            "timesformer": (lambda: hf(t.TimesformerModel, t.TimesformerConfig), 8),
            "videomae": (lambda: hf(t.VideoMAEModel, t.VideoMAEConfig), 16),
            "vivit": (lambda: hf(t.VivitModel, t.VivitConfig), 32),
        }[name]

    known = {
        "resnet50": (lambda: torchvision.models.resnet50().eval(), 1),
        "vitb16": (lambda: timm.create_model("vit_base_patch16_224", num_classes=0).eval(), 1),
    }
    builders = {name: known[name] if name in known else video(name) for name in args.models.split(",")}
    env = dict(os.environ)
    if args.threads:
        torch.set_num_threads(args.threads)
        env["RAYON_NUM_THREADS"] = str(args.threads)
    ratios = {name: [] for name in builders}
    for run in range(args.repeat):
        rows = []
        for name, (build, frames) in builders.items():
            load = os.getloadavg()[0]
            out = subprocess.check_output([args.binary, name, str(args.batch), str(args.iters)], env=env)
            ours = json.loads(out.decode())
            theirs = torch_images_per_s(build(), args.batch, args.iters, frames)
            rows.append((name, frames, theirs, ours["images_per_s"], load))
            ratios[name].append(ours["images_per_s"] / theirs)
        print(f"torch {torch.__version__} ({torch.get_num_threads()} threads, pvrkit {ours['rayon_threads']}, matmuls on {ours.get('matmul', '?')}), batch {args.batch}, {args.iters} timed iterations after a warm-up, run {run + 1}/{args.repeat}\n")
        # T_p: seconds per step, one image or one clip each; relative to ViT-B/16's where it ran.
        vit = next((r for r in rows if r[0] == "vitb16"), None)
        print("| model | N_f | PyTorch img or clip/s | pvrkit img or clip/s | ratio | pvrkit T_p | T_p / ViT-B/16's | 1-min load before |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for name, frames, theirs, ours, load in rows:
            relative = f"{vit[3] / ours:.1f}x" if vit else "–"
            print(f"| {name} | {frames} | {theirs:.3f} | {ours:.3f} | {ours / theirs:.2f}x | {1 / ours:.3f} s | {relative} | {load:.1f} |")
        print(flush=True)
        if args.peak and vit:
            peak = vit_b16_sgemm_peak(args.batch)
            flop = vit_b16_flop_per_image() / 1e9
            print(f"ViT-B/16: {flop:.1f} GFLOP per image; torch sgemm on its linear layers {peak:.0f} GFLOP/s")
            print(f"  PyTorch sustains {vit[2] * flop:.0f} GFLOP/s ({vit[2] * flop / peak:.0%} of that), pvrkit {vit[3] * flop:.0f} GFLOP/s ({vit[3] * flop / peak:.0%})")
            print(f"  1.2x PyTorch would need {1.2 * vit[2] * flop / peak:.0%} of that rate, end to end\n", flush=True)
    if args.repeat > 1:
        for name, r in ratios.items():
            print(f"{name}: median ratio {statistics.median(r):.2f}x over {len(r)} runs (min {min(r):.2f}x, max {max(r):.2f}x)")


if __name__ == "__main__":
    main()
