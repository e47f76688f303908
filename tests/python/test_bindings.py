"""The `pvrkit` Python module (cargo feature `python`; `scripts/setup.sh` builds it
into the project's venv): a trained policy acting from the archive's
frames, and a cache read into numpy arrays.

`Policy.encode` on each recorded frame must give the cache's features for that
frame (the same Rust preprocessing and encoder); `act` must be deterministic per
episode after `reset` and refuse frames of another size.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import TASK, frames, pvrkit_binary

try:
    import pvrkit
except ImportError as error:  # a failure, not a skip: CI must not pass without the module
    raise ImportError(f"the pvrkit module is not built ({error}): run bash scripts/setup.sh") from error


def run(*args: str) -> None:
    result = subprocess.run([str(pvrkit_binary()), *args], capture_output=True, text=True)
    assert result.returncode == 0, f"pvrkit {' '.join(args)} failed:\n{result.stderr}"


@pytest.fixture(scope="module")
def trained(small_archive, tmp_path_factory):
    root = tmp_path_factory.mktemp("bindings")
    cache, runs = root / "cache", root / "runs"
    run("encode", "--archive", str(small_archive), "--pvr", "pixels", "--cache", str(cache))
    run("train", "--cache", str(cache), "--task", TASK, "--augment", "flare", "--seeds", "0", "--steps", "30", "--out", str(runs))
    return cache, runs / "pixels" / TASK / "flare" / "seed0"


def test_read_cache_gives_the_rows_as_arrays(trained):
    cache, _ = trained
    data = pvrkit.read_cache(str(cache), split="test")
    rows = len(data["step"])
    assert data["pvr"] == "pixels" and data["features"].dtype == np.float32
    assert data["features"].shape == (rows, 32 * 32 * 3)
    assert data["proprio"].shape == data["action"].shape == (rows, 4)
    assert data["episode_ids"] == [f"{TASK}/test/{data['seeds'][0]}"] and set(data["episode"]) == {0}
    assert data["progress"][0] == 0.0 and data["progress"][-1] == 1.0
    assert list(data["step"]) == list(range(rows))
    everything = pvrkit.read_cache(str(cache))
    assert len(everything["step"]) > rows and sorted(set(everything["splits"])) == ["test", "train"]


def test_acting_from_frames_matches_the_cache(trained, small_archive):
    cache, run_dir = trained
    data = pvrkit.read_cache(str(cache), split="test")
    policy = pvrkit.Policy.load(str(run_dir))
    assert policy.info()["augmentation"] == "flare"
    [episode] = sorted((small_archive / TASK / "test").glob("*.mcap"))
    images = frames(episode, "corner")
    assert len(images) == len(data["step"])

    rounds = []
    for _ in range(2):
        policy.reset()
        actions = []
        for n, image in enumerate(images):
            np.testing.assert_allclose(policy.encode(image), data["features"][n], atol=1e-5)
            action = policy.act(image, data["proprio"][n].tolist(), n)
            assert action.shape == (4,) and action.dtype == np.float32 and np.all(np.abs(action) < 1)
            actions.append(action)
        rounds.append(np.stack(actions))
    np.testing.assert_array_equal(rounds[0], rounds[1])

    with pytest.raises(ValueError, match="32x32"):
        policy.act(np.zeros((32, 32, 3), dtype=np.uint8), [0.0] * 4, 0)
    with pytest.raises(ValueError):
        policy.act(np.zeros((64, 64, 4), dtype=np.uint8), [0.0] * 4, 0)


def test_a_policy_loads_its_encoder_on_the_device_asked_for_or_says_why_not(trained):
    _, run_dir = trained
    assert pvrkit.Policy.load(str(run_dir), device="cpu").chunk_execution() is None
    with pytest.raises(ValueError, match='device "gpu": expected cpu, cuda or auto'):
        pvrkit.Policy.load(str(run_dir), device="gpu")
    # scripts/setup.sh builds the module without CUDA.
    with pytest.raises(ValueError, match="--device cuda: this pvrkit was built without CUDA"):
        pvrkit.Policy.load(str(run_dir), device="cuda")
