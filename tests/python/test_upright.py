"""Recorded frames are upright as a person sees the scene.

The reference is `upright-reference`: step 0 rendered by MuJoCo's own
renderer from a free camera (always world-z up) placed and aimed like the
named camera. An upright frame 0 is close to it; a flipped or mirrored one is
not. `corner` is mounted upside down in MetaWorld (the recorder turns it by 180
degrees); `behindGripper` is upright already (the recorder leaves it alone).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SIZE, TASK, collect
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def frame_zero(path, camera: str) -> np.ndarray:
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, _, message, image in reader.iter_decoded_messages(topics=[f"/camera/{camera}/image"]):
            assert message.sequence == 0
            return np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3)
    raise AssertionError(f"no frame from {camera} in {path}")


def mse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


@pytest.mark.parametrize("camera", ["corner", "behindGripper"])
def test_frame_zero_matches_the_upright_reference(small_archive, tmp_path, camera):
    out = tmp_path / "reference.rgb"
    result = collect(
        "upright-reference", "--task", TASK, "--seed", "0", "--camera", camera,
        "--size", str(SIZE), "--out", str(out), "--render", "fast",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    reference = np.frombuffer(out.read_bytes(), np.uint8).reshape(SIZE, SIZE, 3)
    frame = frame_zero(small_archive / TASK / "train" / "0.mcap", camera)

    as_recorded = mse(frame, reference)
    flipped = mse(frame[::-1], reference)
    mirrored = mse(frame[:, ::-1], reference)
    print(f"{camera}: MSE to the upright reference {as_recorded:.2f}, vertically flipped {flipped:.2f}, mirrored {mirrored:.2f}")
    assert as_recorded < flipped, (as_recorded, flipped)
    assert as_recorded < mirrored, (as_recorded, mirrored)
    # Same state, same pose, same renderer settings: all but identical.
    assert as_recorded < 5.0


def test_straight_down_camera_has_no_upright(tmp_path):
    result = collect(
        "upright-reference", "--task", TASK, "--seed", "0", "--camera", "topview",
        "--size", "16", "--out", str(tmp_path / "x.rgb"),
    )  # fmt: skip
    assert result.returncode == 2 and result.stderr.startswith("error:"), result.stderr
