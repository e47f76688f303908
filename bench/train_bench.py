#!/usr/bin/env python3
"""Training steps/s of the paper's BC MLP, PyTorch vs pvrkit, in one run on one machine.

    cargo build --release --example train_bench
    /work/torch-venv/bin/python bench/train_bench.py [--steps 300] [--rounds 2]

The network: LayerNorm(2116) -> 512 -> 256 -> 128 -> 4, ReLU, tanh; orthogonal init;
Adam (lr 1e-4, betas 0.9/0.999, eps 1e-8); MSE; batch 128 drawn uniformly with
replacement from 4375 rows (25 demos x 175 frames) of 2048 + 4 + 64 = 2116 inputs.
Both sides read the same synthetic data (written here as raw f32) and use every
core (torch intra-op threads, rayon's pool). The two run alternately, `--rounds`
times, so a colleague's load hits both alike; the median of each is reported.

Also: several seeds at once. pvrkit trains seeds side by side, one core each;
the fair PyTorch counterpart is as many single-threaded processes at once, so
that is measured too. Figures are seed-steps/s (every seed's steps counted).
And the latency of one forward pass for one observation (the acting path
without the encoder).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROWS, FEATURES, PROPRIO, TE = 4375, 2048, 4, 64
INPUT_DIM = FEATURES + PROPRIO + TE
WARMUP = 20


def make_data(directory):
    rng = np.random.default_rng(0)
    inputs = rng.standard_normal((ROWS, INPUT_DIM), dtype=np.float32)
    targets = rng.uniform(-1, 1, (ROWS, 4)).astype(np.float32)
    paths = os.path.join(directory, "inputs.f32"), os.path.join(directory, "targets.f32")
    inputs.astype("<f4").tofile(paths[0])
    targets.astype("<f4").tofile(paths[1])
    return paths


def torch_run(inputs_path, targets_path, steps, threads, seed):
    """One PyTorch training loop; returns (steps/s, forward ms for one observation)."""
    import torch
    from torch import nn

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    x_all = torch.from_numpy(np.fromfile(inputs_path, dtype="<f4").reshape(ROWS, INPUT_DIM))
    y_all = torch.from_numpy(np.fromfile(targets_path, dtype="<f4").reshape(ROWS, 4))
    layers = [nn.LayerNorm(INPUT_DIM)]
    widths = [INPUT_DIM, 512, 256, 128, 4]
    for i in range(4):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        layers.append(nn.ReLU() if i < 3 else nn.Tanh())
    model = nn.Sequential(*layers)
    for m in model.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            nn.init.zeros_(m.bias)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step():
        idx = torch.randint(ROWS, (128,))
        loss = nn.functional.mse_loss(model(x_all[idx]), y_all[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.detach()

    for _ in range(WARMUP):
        step()
    start, cpu_start = time.perf_counter(), time.thread_time()
    losses = [step() for _ in range(steps)]
    steps_per_s = steps / (time.perf_counter() - start)
    # With one thread torch computes on this thread: its CPU time is the work done.
    cpu_ms_per_step = (time.thread_time() - cpu_start) * 1e3 / steps if threads == 1 else None

    one = x_all[:1]
    with torch.no_grad():
        for _ in range(50):
            model(one)
        calls = 2000
        start = time.perf_counter()
        for _ in range(calls):
            model(one)
        forward_ms = (time.perf_counter() - start) * 1e3 / calls
    # Mean training loss of the last WARMUP steps, as pvrkit's last loss-curve point.
    final_loss = float(torch.stack(losses[-WARMUP:]).mean())
    return steps_per_s, forward_ms, cpu_ms_per_step, final_loss


def torch_parallel(inputs_path, targets_path, steps, seeds):
    """`seeds` single-threaded PyTorch processes at once; returns seed-steps/s."""
    code = (
        "import sys, json; sys.path.insert(0, %r); import train_bench as b; "
        "print(json.dumps(b.torch_run(%r, %r, %d, 1, int(sys.argv[1]))))"
        % (os.path.dirname(os.path.abspath(__file__)), inputs_path, targets_path, steps)
    )
    procs = [subprocess.Popen([sys.executable, "-c", code, str(s)], stdout=subprocess.PIPE) for s in range(seeds)]
    rates = [json.loads(p.communicate()[0])[0] for p in procs]
    # Each process timed its own steps after its warm-up; their sum is the aggregate rate.
    return sum(rates)


def rust_run(binary, inputs_path, targets_path, steps, seeds, threads=None):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads)) if threads else None
    out = subprocess.check_output([binary, inputs_path, targets_path, str(INPUT_DIM), str(steps), str(seeds)], env=env)
    return json.loads(out.decode())


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=os.cpu_count() or 2, help="for the side-by-side figures")
    parser.add_argument(
        "--omp-wait-policy",
        choices=["ACTIVE", "PASSIVE"],
        help="for torch's OpenMP threads; PASSIVE saves PyTorch from spin-waiting when other processes load the cores",
    )
    parser.add_argument("--binary", default=os.path.join("target", "release", "examples", "train_bench"))
    args = parser.parse_args()
    if args.omp_wait_policy:
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait_policy  # before torch (and OpenMP) loads
    if not os.path.exists(args.binary):
        sys.exit(f"{args.binary} missing: cargo build --release --example train_bench")

    cores = os.cpu_count() or 1
    print(f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(default)')}")
    print(f"uptime before: {subprocess.check_output(['uptime']).decode().strip()}", flush=True)
    keys = ["torch", "rust", "torch_fwd", "rust_fwd", "torch_par", "rust_par", "torch_cpu", "rust_cpu", "torch_loss", "rust_loss"]
    results = {k: [] for k in keys}
    with tempfile.TemporaryDirectory() as directory:
        inputs_path, targets_path = make_data(directory)
        for round in range(args.rounds):
            rate, fwd, _, loss = torch_run(inputs_path, targets_path, args.steps, cores, 0)
            results["torch"].append(rate)
            results["torch_fwd"].append(fwd)
            results["torch_loss"].append(loss)
            ours = rust_run(args.binary, inputs_path, targets_path, args.steps, 1)
            results["rust"].append(ours["seed_steps_per_s"])
            results["rust_fwd"].append(ours["forward_ms"])
            results["rust_loss"].append(ours["final_loss"])
            if args.seeds > 1:
                results["torch_par"].append(torch_parallel(inputs_path, targets_path, args.steps, args.seeds))
                results["rust_par"].append(
                    rust_run(args.binary, inputs_path, targets_path, args.steps, args.seeds)["seed_steps_per_s"]
                )
            # Work per step on one thread, measured as the thread's CPU time: what load hides least.
            results["torch_cpu"].append(torch_run(inputs_path, targets_path, args.steps, 1, 0)[2])
            results["rust_cpu"].append(rust_run(args.binary, inputs_path, targets_path, args.steps, 1, 1)["cpu_ms_per_step"])
            print(f"round {round + 1}: " + ", ".join(f"{k} {v[-1]:.2f}" for k, v in results.items() if v), flush=True)
    print(f"uptime after: {subprocess.check_output(['uptime']).decode().strip()}")
    med = {k: statistics.median(v) for k, v in results.items() if v}
    print()
    print(f"| | PyTorch {__import__('torch').__version__} | pvrkit | ratio |")
    print("|---|---|---|---|")
    print(f"| 1 seed, {cores} threads: steps/s | {med['torch']:.1f} | {med['rust']:.1f} | {med['rust'] / med['torch']:.2f}x |")
    if "rust_par" in med:
        print(
            f"| {args.seeds} seeds side by side, 1 thread each: seed-steps/s | {med['torch_par']:.1f} | "
            f"{med['rust_par']:.1f} | {med['rust_par'] / med['torch_par']:.2f}x |"
        )
        print(
            f"| pvrkit {args.seeds} seeds side by side vs PyTorch 1 seed on {cores} threads | {med['torch']:.1f} | "
            f"{med['rust_par']:.1f} | {med['rust_par'] / med['torch']:.2f}x |"
        )
    print(
        f"| 1 seed, 1 thread: CPU ms per step | {med['torch_cpu']:.2f} | {med['rust_cpu']:.2f} | "
        f"{med['torch_cpu'] / med['rust_cpu']:.2f}x |"
    )
    print(f"| training loss after {args.steps} steps (same data, seed 0; a sanity check) | {med['torch_loss']:.4f} | {med['rust_loss']:.4f} | |")
    print(f"| forward, 1 observation: ms | {med['torch_fwd']:.3f} | {med['rust_fwd']:.3f} | |")


if __name__ == "__main__":
    main()
