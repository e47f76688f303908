"""Shared fixtures: the schemas from the Rust build, and running the recorder.

The recorder is run as users run it, `python -m pvrkit_collect ...` in a
subprocess, so these tests cover the command line, the worker processes and
the files on disk together.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]

#: Small, quick episodes: drawer-open's expert succeeds in ~90 steps.
TASK = "drawer-open"
SIZE = 64


def pvrkit_binary() -> Path:
    explicit = os.environ.get("PVRKIT_BIN")
    binary = Path(explicit) if explicit else REPO / "target" / "release" / "pvrkit"
    if not binary.is_file():
        pytest.fail(
            f"the pvrkit binary is missing ({binary}): the recorder's schemas come from it. "
            "Build it first (cargo build --release) or point PVRKIT_BIN at one.",
            pytrace=False,
        )
    return binary


@pytest.fixture(scope="session")
def descriptor_set(tmp_path_factory) -> Path:
    """The FileDescriptorSet compiled from schemas/ by the Rust build."""
    path = tmp_path_factory.mktemp("schemas") / "pvrkit.fds"
    subprocess.run([str(pvrkit_binary()), "schema", "export", "--out", str(path)], check=True)
    return path


def recorder_env() -> dict[str, str]:
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def collect(*args: str, **popen) -> subprocess.CompletedProcess:
    """Runs `python -m pvrkit_collect ARGS`, capturing its output."""
    return subprocess.run(
        [sys.executable, "-m", "pvrkit_collect", *args],
        capture_output=True,
        text=True,
        env=recorder_env(),
        **popen,
    )


def record_args(out: Path, descriptor_set: Path, **options) -> list[str]:
    """`record` arguments: small defaults, overridden by keyword (train_episodes=2, ...)."""
    settings = {
        "tasks": TASK,
        "train_episodes": 1,
        "test_episodes": 0,
        "cameras": "corner",
        "image_size": SIZE,
        "max_steps": 175,
        "post_success_steps": 0,
        "render": "fast",
        "workers": 2,
        **options,
    }
    args = ["record", "--out", str(out), "--descriptor-set", str(descriptor_set)]
    for key, value in settings.items():
        if value is True:
            args.append(f"--{key.replace('_', '-')}")
        elif value is not False and value is not None:
            args += [f"--{key.replace('_', '-')}", str(value)]
    return args


def record(out: Path, descriptor_set: Path, **options) -> subprocess.CompletedProcess:
    result = collect(*record_args(out, descriptor_set, **options))
    assert result.returncode == 0, f"recorder failed ({result.returncode}):\n{result.stderr}"
    return result


@pytest.fixture(scope="session")
def small_archive(tmp_path_factory, descriptor_set) -> Path:
    """One train and one test episode with two cameras: an upside-down one
    (corner) and an upright one (behindGripper), and two post-success steps."""
    out = tmp_path_factory.mktemp("archive")
    record(out, descriptor_set, train_episodes=1, test_episodes=1, cameras="corner,behindGripper", post_success_steps=2)
    return out


def frames(path: Path, camera: str) -> list[np.ndarray]:
    """The camera's frames of one episode file, in step order, as uint8 HxWx3
    (read with the independent `mcap` reader, not pvrkit's)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = {}
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, _, message, proto in reader.iter_decoded_messages(topics=[f"/camera/{camera}/image"]):
            out[message.sequence] = np.frombuffer(proto.data, dtype=np.uint8).reshape(proto.height, proto.width, 3)
    return [out[n] for n in sorted(out)]
