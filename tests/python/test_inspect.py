"""`pvrkit inspect`'s recording read back with rerun's own reader: the values
logged must be the archive's frames and the cache's numbers (the Rust test,
tests/inspect.rs, checks the entity layout with the rerun CLI)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import rerun as rr
from conftest import TASK, frames, pvrkit_binary

from pvrkit_collect import inspect_rrd
from pvrkit_collect.errors import UsageError

CAMERAS = ("corner", "behindGripper")


def columns(rrd: Path) -> dict[str, dict]:
    """Per entity path: its `step` values and its component columns, chunks concatenated."""
    found: dict[str, dict] = {}
    for chunk in rr.chunk.RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        entry = found.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            entry.setdefault(name, []).extend(batch.column(name).to_pylist())
    return found


@pytest.fixture(scope="module")
def inspected(small_archive, tmp_path_factory):
    root = tmp_path_factory.mktemp("inspect")
    cache, out = root / "cache", root / "episode.rrd"
    for args in (
        ["encode", "--archive", str(small_archive), "--pvr", "pixels", "--cache", str(cache), "--camera", "behindGripper"],
        ["inspect", "--archive", str(small_archive), "--cache", str(cache), "--episode", f"{TASK}/test/1000000", "--out", str(out)],
    ):
        result = subprocess.run([str(pvrkit_binary()), *args], capture_output=True, text=True)
        assert result.returncode == 0, f"pvrkit {' '.join(args)} failed:\n{result.stderr}"
    mcap = small_archive / TASK / "test" / "1000000.mcap"
    table = pq.read_table(cache / TASK / "test" / "1000000.parquet").to_pandas().sort_values("step")
    return columns(out), mcap, table


def test_frames_of_every_camera_are_the_archive_s(inspected):
    found, mcap, table = inspected
    for camera in CAMERAS:
        expected = frames(mcap, camera)
        logged = found[f"/camera/{camera}"]
        assert logged["step"] == list(range(len(table))) == list(range(len(expected)))
        for n in (0, len(expected) - 1):
            height, width = logged["Image:format"][n][0]["height"], logged["Image:format"][n][0]["width"]
            pixels = np.asarray(logged["Image:buffer"][n][0], dtype=np.uint8).reshape(height, width, 3)
            assert np.array_equal(pixels, expected[n])


def test_numbers_are_the_cache_s(inspected):
    found, _, table = inspected
    features = np.stack(table["feature"].to_numpy()).astype(np.float64)
    norms = np.linalg.norm(features, axis=1)
    cosine = (features[:-1] * features[1:]).sum(axis=1) / (norms[:-1] * norms[1:])
    logged = found["/pixels/cosine_next"]
    assert logged["step"] == list(range(len(table) - 1))
    assert np.allclose(np.ravel(logged["Scalars:scalars"]), cosine, atol=1e-9)

    actions = np.stack(table["action"].to_numpy())
    for column, axis in enumerate(inspect_rrd.AXES):
        assert np.allclose(np.ravel(found[f"/action/{axis}"]["Scalars:scalars"]), actions[:, column], atol=1e-6)
    assert np.allclose(np.ravel(found["/progress"]["Scalars:scalars"]), table["progress"], atol=1e-6)

    # The 3-D PCA, against numpy's SVD (components agree up to sign).
    centred = features - features.mean(axis=0)
    u, s, _ = np.linalg.svd(centred, full_matrices=False)
    expected = u[:, :3] * s[:3]
    [points] = found["/pixels/pca/points"]["Points3D:positions"]
    assert np.allclose(np.abs(np.asarray(points)), np.abs(expected), atol=1e-3 * s[0])
    current = np.concatenate([np.asarray(row) for row in found["/pixels/pca/current"]["Points3D:positions"]])
    assert np.allclose(current, points, atol=1e-6)


def test_progress_colours_run_from_the_first_to_the_last_stop():
    colors = inspect_rrd.progress_colors(np.linspace(0, 1, 50))
    assert colors.dtype == np.uint8 and colors.shape == (50, 3)
    assert colors[0].tolist() == [68, 1, 84] and colors[-1].tolist() == [253, 231, 37]
    # Viridis brightens monotonically from start to end.
    assert np.all(np.diff(colors.astype(int).sum(axis=1)) >= 0)
    assert inspect_rrd.progress_colors([-1.0, 2.0]).tolist() == [[68, 1, 84], [253, 231, 37]]


def test_a_spec_whose_lengths_disagree_is_refused(tmp_path):
    spec = {"episodes": [{"id": "t/test/0", "length": 3, "progress": [0, 1], "action": [], "proprio": [], "success": [], "pvrs": []}]}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(UsageError, match="t/test/0"):
        inspect_rrd.load_spec(path)
