#!/usr/bin/env python3
"""Training windows/s and acting latency of the causal transformer policy (CT), PyTorch vs pvrkit, on the CPU.

    cargo build --release --example ct_bench
    /work/torch-venv/bin/python bench/ct_bench.py [--steps 100] [--rounds 2] [--threads N] [--batches 8,50]
    /work/torch-venv/bin/python bench/ct_bench.py --act-only --rounds 5   # acting alone, no training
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
for both sides. Steps/s after 10 warm-up steps; windows/s = steps/s x 128.

Acting, one step of an episode whose window is full (the chunk at its newest
step): `act`, one episode, the median of 200 calls; batched, B episodes at once
(`--batches`), the median of 50 calls. PyTorch's side is the module's forward
on the window(s) [B, 12, 2116] under no_grad, as a PyTorch policy acts;
pvrkit's is `Policy::act` and `Policy::act_batch`, which keep each step's
embedding while it stays in the window and compute the newest position alone
(docs/BENCHMARKS.md). `--act-only` skips training (both sides act on their
initial weights: the time does not depend on them).

The two sides use the same thread count (torch intra-op threads; pvrkit's
--threads) and run alternately, `--rounds` times, so load on the machine hits
both alike; medians are reported. pvrkit's side is

    target/release/examples/ct_bench --inputs DIR/inputs.f32 --actions DIR/actions.f32 \\
        --episode-length 175 --steps N --threads T --batches 8,50

which prints one JSON line: {"steps_per_s": ..., "windows_per_s": ..., "act_ms": ...,
"act_batch_ms": {"8": ..., "50": ...}} (--steps 0: acting only).
"""

import argparse
import functools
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
WARMUP, ACT_CALLS, ACT_BATCH_CALLS = 10, 200, 50


def make_data(directory):
    rng = np.random.default_rng(0)
    inputs = rng.standard_normal((ROWS, INPUT_DIM), dtype=np.float32)
    actions = rng.uniform(-1, 1, (ROWS, ACTION_DIM)).astype(np.float32)
    paths = os.path.join(directory, "inputs.f32"), os.path.join(directory, "actions.f32")
    inputs.astype("<f4").tofile(paths[0])
    actions.astype("<f4").tofile(paths[1])
    return paths


def torch_run(inputs_path, actions_path, steps, threads, batches, seed=0):
    """One PyTorch training run (none if `steps` is 0); returns (steps/s, act ms, {B: act ms})."""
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

    steps_per_s = 0.0
    if steps:
        for _ in range(WARMUP):
            step()
        start = time.perf_counter()
        for _ in range(steps):
            step()
        steps_per_s = steps / (time.perf_counter() - start)

    model.eval()

    def act_ms(b, calls):
        # The first full window of b episodes (the data's episodes taken in turn).
        starts = [(i % EPISODES) * EPISODE_LENGTH for i in range(b)]
        x = torch.stack([x_all[s : s + CONTEXT] for s in starts])
        m = torch.ones(b, CONTEXT)
        times = []
        with torch.no_grad():
            for _ in range(20):
                model(x, m)
            for _ in range(calls):
                t0 = time.perf_counter()
                model(x, m)
                times.append(time.perf_counter() - t0)
        return statistics.median(times) * 1e3

    return steps_per_s, act_ms(1, ACT_CALLS), {b: act_ms(b, ACT_BATCH_CALLS) for b in batches}


def rust_run(binary, inputs_path, actions_path, steps, threads, batches):
    cmd = [binary, "--inputs", inputs_path, "--actions", actions_path, "--episode-length", str(EPISODE_LENGTH)]
    cmd += ["--steps", str(steps), "--threads", str(threads), "--batches", ",".join(map(str, batches))]
    out = json.loads(subprocess.check_output(cmd).decode().strip().splitlines()[-1])
    return out["windows_per_s"] / BATCH, out["act_ms"], {b: out["act_batch_ms"][str(b)] for b in batches}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="both sides (default: all cores)")
    parser.add_argument("--batches", default="8,50", help="episodes per batched act, separated by commas")
    parser.add_argument("--act-only", action="store_true", help="time acting alone (no training)")
    parser.add_argument("--torch-only", action="store_true", help="run the PyTorch side alone")
    parser.add_argument("--binary", default=os.path.join("target", "release", "examples", "ct_bench"))
    args = parser.parse_args()
    if not args.torch_only and not os.path.exists(args.binary):
        sys.exit(
            f"{args.binary} is missing: build it with `cargo build --release --example ct_bench`, "
            "or pass --torch-only to run the PyTorch side alone"
        )
    steps = 0 if args.act_only else args.steps
    batches = [int(b) for b in args.batches.split(",") if b]

    import torch

    sides = ["PyTorch"] + ([] if args.torch_only else ["pvrkit"])
    runs = {s: [] for s in sides}  # (windows/s, act ms, {B: act ms}) per round
    with tempfile.TemporaryDirectory() as directory:
        inputs_path, actions_path = make_data(directory)
        for round in range(args.rounds):
            for side in sides:
                run = torch_run if side == "PyTorch" else functools.partial(rust_run, args.binary)
                rate, act, batched = run(inputs_path, actions_path, steps, args.threads, batches)
                runs[side].append((rate * BATCH, act, batched))
                acts = ", ".join(f"B={b} {batched[b]:.3f} ms" for b in batches)
                print(f"round {round + 1}: {side} {rate * BATCH:.1f} windows/s, act {act:.3f} ms, {acts}", flush=True)

    def median(side, pick):
        return statistics.median(pick(r) for r in runs[side])

    names = {"PyTorch": f"PyTorch {torch.__version__}", "pvrkit": "pvrkit"}
    if steps:
        print()
        print(f"CT training, batch {BATCH} windows of {CONTEXT}, chunk {CHUNK}, {steps} steps, {args.rounds} round(s)")
        print()
        print("| side | threads | windows/s (median) |")
        print("|---|---|---|")
        for s in sides:
            print(f"| {names[s]} | {args.threads} | {median(s, lambda r: r[0]):.1f} |")
        if "pvrkit" in runs:
            ratio = median("pvrkit", lambda r: r[0]) / median("PyTorch", lambda r: r[0])
            print(f"| ratio pvrkit/PyTorch (higher: pvrkit faster) | | {ratio:.2f}x |")
    print()
    print(f"CT acting, one step of full windows of {CONTEXT}, {args.rounds} round(s): ms per call (median)")
    print()
    columns = ["act (1 episode)"] + [f"act_batch B={b}" for b in batches]
    print("| side | threads | " + " | ".join(columns) + " |")
    print("|---|---|" + "---|" * len(columns))
    cells = {s: [median(s, lambda r: r[1])] + [median(s, lambda r, b=b: r[2][b]) for b in batches] for s in sides}
    for s in sides:
        print(f"| {names[s]} | {args.threads} | " + " | ".join(f"{v:.3f}" for v in cells[s]) + " |")
    if "pvrkit" in cells:
        ratios = [t / p for t, p in zip(cells["PyTorch"], cells["pvrkit"])]
        print("| speed-up PyTorch ms / pvrkit ms (≥ 1: pvrkit as fast or faster) | | " + " | ".join(f"{r:.2f}x" for r in ratios) + " |")


if __name__ == "__main__":
    main()
