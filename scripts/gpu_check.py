#!/usr/bin/env python3
"""The device half of `bash scripts/gpu_check.sh run` (see there): parity of every encoder
family on the GPU with the CPU's features, the CUDA training engine against the CPU's loss
curves, and pvrkit's speed against the device's own PyTorch at the same dtype and batch.

Needs only the standard library and, for the PyTorch columns, torch, timm, torchvision and
transformers (the GPU machine has them; without them those columns say so). Prints one
table and writes every figure as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

#: Largest relative error (max |a - b| over the reference's largest |value|) a precision may show.
BOUNDS = {"f32": 5e-3, "bf16": 6e-2, "f16": 2e-2}


def precisions(device: str) -> list[str]:
    """f32 and the GPU's bf16; on the CPU (a dry run) f16, since bf16 is refused there."""
    return ["f32", "bf16"] if device == "cuda" else ["f32", "f16"]
#: The PVRs timed against PyTorch, and the features per pass.
TIMED = {"vc1-vitb16": 64, "mocov2-resnet50": 64, "timesformer-k400": 8}
#: The two lengths of training whose difference gives steps/s without start-up time.
SHORT, LONG = 200, 1200
#: What `--quick` (a dry run of the script on a CPU) times instead: small batches, short runs.
QUICK_TIMED, QUICK_SHORT, QUICK_LONG = {"random-resnet18": 2}, 20, 60


def sh(*argv, check=True) -> subprocess.CompletedProcess:
    done = subprocess.run([str(a) for a in argv], capture_output=True, text=True)
    if check and done.returncode != 0:
        raise SystemExit(f"failed: {' '.join(map(str, argv))}\n{done.stderr[-3000:]}")
    return done


class Check:
    def __init__(self, args):
        self.args = args
        self.pvrkit = args.pvrkit
        self.work = Path(args.work)
        self.pack = Path(args.pack)
        self.rows: list[dict] = []
        self.weights: dict[str, Path] = {}

    def weights_of(self, pvr: str) -> list[str]:
        if pvr in ("pixels", "random-resnet18"):
            return []
        if pvr not in self.weights:
            path = self.work / "weights" / f"{pvr}.safetensors"
            path.parent.mkdir(parents=True, exist_ok=True)
            sh(self.pvrkit, "pvr", "synth-weights", "--pvr", pvr, "--out", path)
            self.weights[pvr] = path
        return ["--weights", str(self.weights[pvr])]

    def parity(self, pvr: str, dtype: str) -> None:
        cache = self.work / "caches" / dtype / pvr
        started = time.perf_counter()
        encoded = sh(
            self.pvrkit, "encode", "--archive", self.pack / "archive", "--pvr", pvr, *self.weights_of(pvr),
            "--splits", "test", "--device", self.args.device, "--dtype", dtype, "--cache", cache, check=False,
        )  # fmt: skip
        row = {"check": "parity", "what": pvr, "dtype": dtype, "seconds": time.perf_counter() - started}
        if encoded.returncode != 0:
            row.update(ok=False, error=encoded.stderr.strip().splitlines()[-1:])
        else:
            compared = json.loads(sh(self.pvrkit, "cache", "compare", "--json", self.pack / "cpu" / pvr, cache).stdout)
            row.update(compared, ok=compared["relative_error"] <= BOUNDS[dtype])
        self.rows.append(row)

    def train(self, policy: str, steps: int, out: Path) -> dict:
        extra = ["--policy", "ct", "--augment", "none"] if policy == "ct" else ["--augment", "te"]
        sh(
            self.pvrkit, "train", "--cache", self.pack / "cpu" / "mocov2-resnet50", "--task", "drawer-open",
            *extra, "--seeds", "0", "--steps", steps, "--log-every", "50", "--device", self.args.device,
            "--overwrite", "--out", out,
        )  # fmt: skip
        run_json = next(out.rglob("run.json"))
        run = json.loads(run_json.read_text())
        # The wall time is beside run.json (which the same inputs make byte for byte).
        run["wall_seconds"] = json.loads((run_json.parent / "timing.json").read_text())["wall_seconds"]
        return run

    def training(self, policy: str) -> None:
        reference = json.loads(next((self.pack / "runs" / policy).rglob("run.json")).read_text())
        ours = self.train(policy, 300, self.work / "runs" / policy / "300")
        cpu = {p["step"]: p["loss"] for p in reference["loss_curve"]}
        gaps = [abs(p["loss"] - cpu[p["step"]]) / max(abs(cpu[p["step"]]), 1e-12) for p in ours["loss_curve"] if p["step"] in cpu]
        short_steps, long_steps = self.lengths()
        short = self.train(policy, short_steps, self.work / "runs" / policy / "short")
        long = self.train(policy, long_steps, self.work / "runs" / policy / "long")
        steps_per_s = (long_steps - short_steps) / max(long["wall_seconds"] - short["wall_seconds"], 1e-9)
        self.rows.append({
            "check": "training", "what": policy, "dtype": "f32", "engine": ours.get("engine", "fused-cpu"),
            "loss_points": len(gaps), "max_relative_loss_gap": max(gaps, default=math.nan),
            "ok": bool(gaps) and max(gaps) < 0.05, "pvrkit_steps_per_s": steps_per_s,
            "batch": long["hyperparameters"]["batch"],
            "torch_steps_per_s": self.torch_training(policy, long),
        })  # fmt: skip

    def lengths(self) -> tuple[int, int]:
        return (QUICK_SHORT, QUICK_LONG) if self.args.quick else (SHORT, LONG)

    def speed(self, pvr: str, batch: int, dtype: str) -> None:
        bench = sh(
            self.pvrkit, "pvr", "bench", "--pvr", pvr, *self.weights_of(pvr), "--device", self.args.device,
            "--dtype", dtype, "--batch", batch, "--iterations", 2 if self.args.quick else 10, "--json",
        )  # fmt: skip
        ours = json.loads(bench.stdout)
        theirs = self.torch_encode(pvr, batch, dtype, ours["window"])
        self.rows.append({
            "check": "speed", "what": pvr, "dtype": dtype, "batch": batch,
            "pvrkit_features_per_s": ours["features_per_second"], "torch_features_per_s": theirs,
            "ratio": ours["features_per_second"] / theirs if theirs else None,
        })  # fmt: skip

    # ------------------------------------------------------------------ PyTorch's side

    def torch_device(self):
        try:
            import torch
        except ImportError:
            return None, None
        return torch, torch.device("cuda" if self.args.device == "cuda" else "cpu")

    def torch_encode(self, pvr: str, batch: int, dtype: str, window: int) -> float | None:
        """Features/s of the same network in PyTorch eager, doing what `pvr bench` does: uint8
        frames on the host to the device, normalised, the forward pass, the features back."""
        torch, device = self.torch_device()
        if torch is None:
            return None
        try:
            if pvr.endswith("resnet50"):
                import torchvision

                model = torchvision.models.resnet50()
                model.fc = torch.nn.Identity()
            elif pvr.endswith("vitb16"):
                import timm

                model = timm.create_model("vit_base_patch16_224", num_classes=0)
            else:
                from transformers import TimesformerConfig, TimesformerModel

                model = TimesformerModel(TimesformerConfig())
        except ImportError as missing:
            print(f"PyTorch side of {pvr} skipped: {missing}", file=sys.stderr)
            return None
        precision = {"f32": torch.float32, "bf16": torch.bfloat16, "f16": torch.float16}[dtype]
        model = model.eval().to(device=device, dtype=precision)
        frames = torch.randint(0, 255, (batch * window, 224, 224, 3), dtype=torch.uint8)
        mean = torch.tensor([0.485, 0.456, 0.406], device=device).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225], device=device).view(1, 3, 1, 1)

        def one_pass():
            x = frames.to(device).permute(0, 3, 1, 2).float().div(255).sub(mean).div(std).to(precision)
            if window > 1:
                y = model(pixel_values=x.view(batch, window, 3, 224, 224)).last_hidden_state[:, 0]
            else:
                y = model(x)
            return y.float().cpu()

        times = []
        with torch.inference_mode():
            for index in range(12):
                started = time.perf_counter()
                one_pass()
                if index >= 2:
                    times.append(time.perf_counter() - started)
        return batch / statistics.median(times)

    def torch_training(self, policy: str, run: dict) -> float | None:
        """Steps/s of the same network and batch in PyTorch eager (Adam, MSE), data on the device."""
        torch, device = self.torch_device()
        if torch is None:
            return None
        nn = torch.nn
        h = run["hyperparameters"]
        batch, dim = h["batch"], run["input"]["input_dim"]
        rows = 4375
        x_all = torch.randn(rows, dim, device=device)
        y_all = torch.rand(rows, 4, device=device) * 2 - 1
        if policy == "mlp":
            widths = [dim, *h.get("hidden", [512, 256, 128]), 4]
            layers = [nn.LayerNorm(dim)]
            for i in range(len(widths) - 1):
                layers += [nn.Linear(widths[i], widths[i + 1]), nn.ReLU() if i < len(widths) - 2 else nn.Tanh()]
            model = nn.Sequential(*layers).to(device)

            def loss():
                idx = torch.randint(rows, (batch,), device=device)
                return nn.functional.mse_loss(model(x_all[idx]), y_all[idx])

        else:
            t = h.get("transformer", {})
            width, heads, context, chunk = t.get("width", 256), t.get("heads", 4), t.get("context", 12), t.get("chunk", 12)
            block = nn.TransformerEncoderLayer(width, heads, width * t.get("mlp_ratio", 4), dropout=0.0,
                                               activation="gelu", batch_first=True, norm_first=True)  # fmt: skip
            parts = nn.ModuleDict({
                "norm": nn.LayerNorm(dim), "embed": nn.Linear(dim, width), "block": block,
                "final": nn.LayerNorm(width), "head": nn.Linear(width, chunk * 4),
            }).to(device)  # fmt: skip
            position = nn.Parameter(torch.randn(context, width, device=device) * 0.02)
            mask = torch.full((context, context), -math.inf, device=device).triu(1)
            model = nn.ModuleList([parts]).to(device)
            model.register_parameter("position", position)

            def loss():
                end = torch.randint(context, rows, (batch,), device=device)
                window = end[:, None] + torch.arange(-(context - 1), 1, device=device)
                x = x_all[window]
                hidden = parts["block"](parts["embed"](parts["norm"](x)) + position, src_mask=mask)
                out = torch.tanh(parts["head"](parts["final"](hidden))).view(batch, context, chunk, 4)
                target = y_all[(window[..., None] + torch.arange(chunk, device=device)).clamp(max=rows - 1)]
                return ((out - target) ** 2).mean()

        optimiser = torch.optim.Adam(model.parameters(), lr=h.get("lr", 1e-4))

        def step():
            value = loss()
            optimiser.zero_grad(set_to_none=True)
            value.backward()
            optimiser.step()

        for _ in range(20):
            step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        short_steps, long_steps = self.lengths()
        started = time.perf_counter()
        for _ in range(long_steps - short_steps):
            step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return (long_steps - short_steps) / (time.perf_counter() - started)


def table(rows: list[dict]) -> str:
    lines = ["| check | what | dtype | figure | PyTorch | ratio | ok |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["check"] == "parity":
            figure = (f"rel. error {r['relative_error']:.2e}, min cos {r['min_cosine']:.5f}, {r['rows']} rows"
                      if "relative_error" in r else f"error: {r.get('error')}")  # fmt: skip
            torch_side, ratio = "", ""
        elif r["check"] == "training":
            figure = f"loss gap {r['max_relative_loss_gap']:.2e} ({r['engine']}), {r['pvrkit_steps_per_s']:.0f} steps/s"
            torch_side = f"{r['torch_steps_per_s']:.0f} steps/s" if r["torch_steps_per_s"] else "n/a"
            ratio = f"{r['pvrkit_steps_per_s'] / r['torch_steps_per_s']:.2f}x" if r["torch_steps_per_s"] else ""
        else:
            figure = f"{r['pvrkit_features_per_s']:.1f} features/s (batch {r['batch']})"
            torch_side = f"{r['torch_features_per_s']:.1f}" if r["torch_features_per_s"] else "n/a"
            ratio = f"{r['ratio']:.2f}x" if r["ratio"] else ""
        ok = {True: "yes", False: "NO", None: ""}[r.get("ok")]
        lines.append(f"| {r['check']} | {r['what']} | {r['dtype']} | {figure} | {torch_side} | {ratio} | {ok} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pvrkit", required=True)
    parser.add_argument("--pack", required=True)
    parser.add_argument("--work", required=True)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out", required=True)
    parser.add_argument("--quick", action="store_true", help="small batches and short runs: a dry run on a CPU")
    parser.add_argument("pvrs", nargs="+")
    args = parser.parse_args()
    check = Check(args)
    started = time.perf_counter()
    for pvr in args.pvrs:
        for dtype in precisions(args.device):
            check.parity(pvr, dtype)
            print(table(check.rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    for policy in ("mlp", "ct"):
        check.training(policy)
    for pvr, batch in (QUICK_TIMED if args.quick else TIMED).items():
        for dtype in precisions(args.device):
            check.speed(pvr, batch, dtype)
    torch, _ = check.torch_device()
    environment = {
        "device": args.device, "python": platform.python_version(), "torch": getattr(torch, "__version__", None),
        "gpu": torch.cuda.get_device_name(0) if torch is not None and args.device == "cuda" else platform.processor(),
        "seconds": time.perf_counter() - started,
    }  # fmt: skip
    Path(args.out).write_text(json.dumps({"environment": environment, "rows": check.rows}, indent=1))
    print(json.dumps(environment))
    print(table(check.rows))
    return 0 if all(r.get("ok", True) for r in check.rows) else 1


if __name__ == "__main__":
    sys.exit(main())
