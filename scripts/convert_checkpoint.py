#!/usr/bin/env python3
"""Re-saves a checkpoint that candle can't read as a zip-format torch.save file.

Used by `pvrkit pvr convert` (which embeds this file) for legacy (pre-1.6,
non-zip) `torch.save` files such as MoCo's and SwAV's `.pth.tar`, and for
TorchScript archives such as OpenAI's CLIP `.pt`. It keeps the checkpoint's
structure (nested dicts of tensors, so pvrkit's layout rules still apply) and
drops everything else (optimizer hyper-parameters, argparse namespaces, code).
pvrkit then normalises the keys and writes safetensors.

    python convert_checkpoint.py INPUT OUTPUT.pth

Needs torch. Unpickling runs code from the file: convert only files you trust.
"""

import sys


def tensors_only(obj):
    """Nested dicts of tensors, everything else dropped; None if nothing is left."""
    import torch

    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().contiguous()
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            if not isinstance(key, (str, int)):
                continue
            kept = tensors_only(value)
            if kept is not None:
                out[str(key)] = kept
        return out or None
    return None


def load(path):
    import torch

    # TorchScript first: torch.load refuses those archives.
    try:
        module = torch.jit.load(path, map_location="cpu")
        return module.state_dict(), "TorchScript"
    except Exception:
        pass
    return torch.load(path, map_location="cpu", weights_only=False), "torch.save"


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: convert_checkpoint.py INPUT OUTPUT.pth")
    try:
        import torch
    except ImportError:
        sys.exit("this converter needs torch in the Python it runs with (pip install torch), or pass --python")
    source, target = sys.argv[1], sys.argv[2]
    obj, kind = load(source)
    kept = tensors_only(dict(obj) if hasattr(obj, "items") else obj)
    if not kept:
        sys.exit(f"{source}: no tensors found in the {kind} file")
    torch.save(kept, target)
    count = 0
    stack = [kept]
    while stack:
        d = stack.pop()
        for v in d.values():
            if isinstance(v, dict):
                stack.append(v)
            else:
                count += 1
    print(f"{source}: {kind} file, {count} tensors re-saved to {target}", file=sys.stderr)


if __name__ == "__main__":
    main()
