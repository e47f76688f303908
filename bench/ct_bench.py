#!/usr/bin/env python3
"""Training windows/s of the causal transformer policy (CT), PyTorch vs pvrkit, on the CPU.

    cargo build --release --example ct_bench
    /work/torch-venv/bin/python bench/ct_bench.py [--steps 100] [--rounds 2] [--threads N]
    /work/torch-venv/bin/python bench/ct_bench.py --torch-only --steps 20 --rounds 1

The CT (the definition in scripts/fixtures/make_transformer_fixture.py, at full
size): LayerNorm(2116) -> embed 256 + learned position (context 12) -> one pre-LN
block (4 heads, MLP 1024, exact GELU, dropout 0) -> LayerNorm -> head 12 x 4, tanh.
A query attends the keys at or before it that are real steps (and itself).
Training: batches of 128 windows, each the up-to-12 rows ending at a uniformly
drawn row, within its episode, front-padded with zeros (mask 0); each position's
targets are the 12 actions from its own step on, valid while inside the episode;
masked MSE, Adam (lr 1e-4, betas 0.9/0.999, eps 1e-8). Data: 25 episodes x 175
steps = 4375 rows of 2048 + 4 + 64 = 2116 standard-normal inputs and 4 uniform
actions in -1..1, written here as raw little-endian f32 (inputs.f32, actions.f32)
for both sides. Steps/s after 10 warm-up steps; windows/s = steps/s x 128. `act`:
one forward of one window [1, 12, 2116], the median of 200 calls.

The two sides use the same thread count (torch intra-op threads; pvrkit's
--threads) and run alternately, `--rounds` times, so load on the machine hits
both alike; medians are reported. pvrkit's side is

    target/release/examples/ct_bench --inputs DIR/inputs.f32 --actions DIR/actions.f32 \\
        --episode-length 175 --steps N --threads T

which prints one JSON line: {"steps_per_s": ..., "windows_per_s": ..., "act_ms": ...}.
"""

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

EPISODES, EPISODE_LENGTH = 25, 175
ROWS = EPISODES * EPISODE_LENGTH
INPUT_DIM, ACTION_DIM = 2048 + 4 + 64, 4
WIDTH, HEADS, MLP, CONTEXT, CHUNK, BATCH, LR = 256, 4, 1024, 12, 12, 128, 1e-4
WARMUP, ACT_CALLS = 10, 200


def make_data(directory):
    rng = np.random.default_rng(0)
    inputs = rng.standard_normal((ROWS, INPUT_DIM), dtype=np.float32)
    actions = rng.uniform(-1, 1, (ROWS, ACTION_DIM)).astype(np.float32)
    paths = os.path.join(directory, "inputs.f32"), os.path.join(directory, "actions.f32")
    inputs.astype("<f4").tofile(paths[0])
    actions.astype("<f4").tofile(paths[1])
    return paths


def torch_run(inputs_path, actions_path, steps, threads, seed=0):
    """One PyTorch training run; returns (steps/s, act ms)."""
    import torch
    from torch import nn

    torch.set_num_threads(threads)
    torch.manual_seed(seed)

    class CausalTransformer(nn.Module):
        def __init__(self):
            super().__init__()
            self.input_norm = nn.LayerNorm(INPUT_DIM)
            self.embed = nn.Linear(INPUT_DIM, WIDTH)
            self.position = nn.Parameter(torch.randn(CONTEXT, WIDTH) * 0.02)
            self.block = nn.TransformerEncoderLayer(
                WIDTH, HEADS, MLP, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
            )
            self.final_norm = nn.LayerNorm(WIDTH)
            self.head = nn.Linear(WIDTH, CHUNK * ACTION_DIM)

        def forward(self, x, m):
            b, w, _ = x.shape
            allowed = causal & ((m[:, None, :] > 0) | eye)  # [B, W, W], query x key
            mask = torch.zeros(allowed.shape).masked_fill(~allowed, -math.inf).repeat_interleave(HEADS, dim=0)
            h = self.block(self.embed(self.input_norm(x)) + self.position, src_mask=mask)
            return torch.tanh(self.head(self.final_norm(h))).reshape(b, w, CHUNK, ACTION_DIM)

    causal = torch.ones(CONTEXT, CONTEXT).tril().bool()
    eye = torch.eye(CONTEXT, dtype=torch.bool)
    x_all = torch.from_numpy(np.fromfile(inputs_path, dtype="<f4").reshape(ROWS, INPUT_DIM))
    a_all = torch.from_numpy(np.fromfile(actions_path, dtype="<f4").reshape(ROWS, ACTION_DIM))
    episode_start = torch.arange(ROWS) // EPISODE_LENGTH * EPISODE_LENGTH
    back = torch.arange(-(CONTEXT - 1), 1)  # window slot p holds step end - (CONTEXT - 1) + p
    ahead = torch.arange(CHUNK)

    def batch():
        end = torch.randint(ROWS, (BATCH,))
        start = episode_start[end][:, None]
        t = end[:, None] + back  # [B, W]
        m = t >= start
        x = x_all[t.clamp(min=0)] * m[..., None]
        tk = t[..., None] + ahead  # [B, W, C]
        v = m[..., None] & (tk < start[..., None] + EPISODE_LENGTH)
        y = a_all[tk.clamp(max=ROWS - 1)] * v[..., None]
        return x, m.float(), y, v.float()

    model = CausalTransformer()
    opt = torch.optim.Adam(model.parameters(), lr=LR, betas=(0.9, 0.999), eps=1e-8)

    def step():
        x, m, y, v = batch()
        w = m[..., None] * v
        loss = (w[..., None] * (model(x, m) - y) ** 2).sum() / (ACTION_DIM * w.sum())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(WARMUP):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    steps_per_s = steps / (time.perf_counter() - start)

    model.eval()
    one = x_all[:CONTEXT][None]  # the first full window of episode 0
    ones = torch.ones(1, CONTEXT)
    times = []
    with torch.no_grad():
        for _ in range(20):
            model(one, ones)
        for _ in range(ACT_CALLS):
            t0 = time.perf_counter()
            model(one, ones)
            times.append(time.perf_counter() - t0)
    return steps_per_s, statistics.median(times) * 1e3


def rust_run(binary, inputs_path, actions_path, steps, threads):
    cmd = [binary, "--inputs", inputs_path, "--actions", actions_path, "--episode-length", str(EPISODE_LENGTH)]
    cmd += ["--steps", str(steps), "--threads", str(threads)]
    out = json.loads(subprocess.check_output(cmd).decode().strip().splitlines()[-1])
    return out["windows_per_s"] / BATCH, out["act_ms"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="both sides (default: all cores)")
    parser.add_argument("--torch-only", action="store_true", help="run the PyTorch side alone")
    parser.add_argument("--binary", default=os.path.join("target", "release", "examples", "ct_bench"))
    args = parser.parse_args()
    if not args.torch_only and not os.path.exists(args.binary):
        sys.exit(
            f"{args.binary} is missing: build it with `cargo build --release --example ct_bench`, "
            "or pass --torch-only to run the PyTorch side alone"
        )

    import torch

    sides = ["PyTorch"] + ([] if args.torch_only else ["pvrkit"])
    rates, acts = {s: [] for s in sides}, {s: [] for s in sides}
    with tempfile.TemporaryDirectory() as directory:
        inputs_path, actions_path = make_data(directory)
        for round in range(args.rounds):
            for side in sides:
                if side == "PyTorch":
                    rate, act = torch_run(inputs_path, actions_path, args.steps, args.threads)
                else:
                    rate, act = rust_run(args.binary, inputs_path, actions_path, args.steps, args.threads)
                rates[side].append(rate * BATCH)
                acts[side].append(act)
                print(f"round {round + 1}: {side} {rate * BATCH:.1f} windows/s, act {act:.3f} ms", flush=True)

    med = {s: (statistics.median(rates[s]), statistics.median(acts[s])) for s in sides}
    names = {"PyTorch": f"PyTorch {torch.__version__}", "pvrkit": "pvrkit"}
    print()
    print(f"CT training, batch {BATCH} windows of {CONTEXT}, chunk {CHUNK}, {args.steps} steps, {args.rounds} round(s)")
    print()
    print("| side | threads | windows/s (median) | act ms (median) |")
    print("|---|---|---|---|")
    for s in sides:
        print(f"| {names[s]} | {args.threads} | {med[s][0]:.1f} | {med[s][1]:.3f} |")
    if "pvrkit" in med:
        t, p = med["PyTorch"], med["pvrkit"]
        print(f"| ratio pvrkit/PyTorch (windows/s: higher is faster; act: lower is faster) | | {p[0] / t[0]:.2f}x | {p[1] / t[1]:.2f}x |")


if __name__ == "__main__":
    main()
