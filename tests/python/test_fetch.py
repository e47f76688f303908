"""The Fetch suite (`--suite fetch`): a tiny archive through the whole
pipeline, the experts, determinism, and bad input.

The archive is read back with the independent `mcap` reader and validated by
`pvrkit archive validate`; its features are encoded (pixels), a policy is
trained a few steps and rolled out for one episode by `evaluate` in Fetch.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import collect, frames, pvrkit_binary, record, record_args
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from test_bad_input import refused
from test_determinism import raw_messages

from pvrkit_collect.suites import expert_first_success, get_suite

TASKS = ("push", "reach")
SIZE = 32
FETCH = {"suite": "fetch", "tasks": ",".join(TASKS), "cameras": "overview", "image_size": SIZE, "max_steps": 50}


def pvrkit(*args: str) -> str:
    result = subprocess.run([str(pvrkit_binary()), *args], capture_output=True, text=True)
    assert result.returncode == 0, f"pvrkit {' '.join(args)} failed:\n{result.stderr}"
    return result.stdout + result.stderr


@pytest.fixture(scope="module")
def fetch_archive(descriptor_set, tmp_path_factory) -> Path:
    """Two tasks × (one train, one test) episodes."""
    out = tmp_path_factory.mktemp("fetch")
    record(out, descriptor_set, train_episodes=1, test_episodes=1, **FETCH)
    return out


def steps_and_metadata(path: Path):
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        steps = [proto for _, _, _, proto in reader.iter_decoded_messages(topics=["/robot/step"])]
        stream.seek(0)
        metadata = {record.name: dict(record.metadata) for record in make_reader(stream).iter_metadata()}
    return steps, metadata


@pytest.mark.parametrize("task", ["reach", "push", "pick-and-place"])
def test_the_expert_succeeds_on_a_fixed_seed(task):
    assert expert_first_success(get_suite("fetch"), task, 0, 50) is not None


def test_the_archive_validates(fetch_archive):
    assert "4 episode(s), no problems" in pvrkit("archive", "validate", str(fetch_archive))


def test_the_independent_reader_sees_the_archive_format(fetch_archive):
    files = sorted(path.relative_to(fetch_archive).as_posix() for path in fetch_archive.glob("*/*/*.mcap"))
    assert files == [f"{task}/{split}" for task in TASKS for split in ("test/1000000.mcap", "train/0.mcap")]
    for task in TASKS:
        path = fetch_archive / task / "train" / "0.mcap"
        steps, metadata = steps_and_metadata(path)
        episode, outcome = metadata["pvrkit.episode"], metadata["pvrkit.outcome"]
        assert episode["suite"] == "fetch" and episode["env_name"] == get_suite("fetch").env_name(task)
        assert episode["image_flip"] == "none" and episode["gymnasium_robotics_version"]
        assert outcome["success"] == "true" and int(outcome["length"]) == len(steps)
        assert [step.success for step in steps] == [False] * (len(steps) - 1) + [True]
        for step in steps:
            assert len(step.observation) == 39 and list(step.proprio) == list(step.observation[:4])
            assert len(step.action) == 4 and all(-1 <= a <= 1 for a in step.action)
            assert 0 <= step.proprio[3] <= 1  # the gripper opening
        # observation[4:] is Fetch's own: the grip site again, and the goal at its end.
        first = np.array(steps[0].observation)
        np.testing.assert_array_equal(first[4:7], first[0:3])
        # Fetch's success: the goal distance after the action below 5 cm.
        assert [step.info.obj_to_target < 0.05 for step in steps] == [step.success for step in steps]
        (frame, *_) = frames(path, "overview")
        assert frame.shape == (SIZE, SIZE, 3) and frame.std() > 10, "a blank frame"


def test_same_seed_same_episode(fetch_archive, descriptor_set, tmp_path):
    record(tmp_path, descriptor_set, train_episodes=1, test_episodes=1, workers=1, **FETCH)
    for path in fetch_archive.glob("*/*/*.mcap"):
        first, second = raw_messages(path), raw_messages(tmp_path / path.relative_to(fetch_archive))
        assert len(first) == len(second) > 0
        assert first == second, f"{path.relative_to(fetch_archive)} differs"


def test_encode_train_and_evaluate_one_episode(fetch_archive, tmp_path):
    cache, runs, out = tmp_path / "cache", tmp_path / "runs", tmp_path / "eval"
    pvrkit("encode", "--archive", str(fetch_archive), "--pvr", "pixels", "--cache", str(cache))
    pvrkit("train", "--cache", str(cache), "--task", "push", "--augment", "te", "--seeds", "0", "--steps", "20", "--out", str(runs))
    run = runs / "pixels" / "push" / "te" / "seed0"
    info = json.loads((run / "run.json").read_text())
    spec = {
        "runs": [
            {
                "run": str(run), "policy_sha256": "test", "weights": None, "pvr": "pixels", "task": "push",
                "task_set": "push", "augmentation": "te", "seed": 0, "policy": "mlp", "chunk_execution": None,
                "cache_key_hash": info["cache"]["key_hash"], "camera": "overview", "image_size": SIZE,
                "render": "fast", "max_steps": 5, "suite": "fetch",
            }
        ],
        "episode_seeds": [1000000],
    }  # fmt: skip
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    result = collect("evaluate", "--spec", str(tmp_path / "spec.json"), "--out", str(out), "--workers", "1")
    assert result.returncode == 0, result.stderr
    (row,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert row["task"] == "push" and row["episode_seed"] == 1000000
    assert 1 <= row["steps"] <= 5 and row["success"] == (row["first_success_step"] is not None)


def test_a_metaworld_task_under_fetch_is_refused_listing_the_fetch_tasks(tmp_path, descriptor_set):
    result = collect(*record_args(tmp_path / "out", descriptor_set, **{**FETCH, "tasks": "push,drawer-open"}))
    refused(result, "unknown task drawer-open in suite fetch", "MetaWorld task, --suite metaworld", "valid tasks: pick-and-place, push, reach")
    assert not (tmp_path / "out").exists()


def test_an_unknown_task_is_refused_listing_the_suites_tasks(tmp_path, descriptor_set):
    result = collect(*record_args(tmp_path / "out", descriptor_set, **{**FETCH, "tasks": "slide"}))
    refused(result, "unknown task slide in suite fetch; valid tasks: pick-and-place, push, reach")


def test_a_fetch_task_under_metaworld_gets_a_hint(tmp_path, descriptor_set):
    result = collect(*record_args(tmp_path / "out", descriptor_set, tasks="pick-and-place"))
    refused(result, "unknown task pick-and-place in suite metaworld", "Fetch task, --suite fetch")


def test_an_unknown_camera_lists_the_suites_view_and_the_models_cameras(tmp_path, descriptor_set):
    result = collect(*record_args(tmp_path / "out", descriptor_set, **{**FETCH, "cameras": "corner"}))
    refused(result, "unknown camera corner for task push", "overview, head_camera_rgb")


def test_one_task_name_of_two_suites_does_not_mix_in_one_archive(tmp_path, descriptor_set):
    # MetaWorld's push first (3 steps suffice: a test episode is kept whatever its outcome).
    first = collect(*record_args(tmp_path, descriptor_set, tasks="push", train_episodes=0, test_episodes=1, max_steps=3))
    assert first.returncode == 0, first.stderr
    result = collect(*record_args(tmp_path, descriptor_set, **{**FETCH, "tasks": "push"}, train_episodes=0, test_episodes=1))
    refused(result, "recorded with other settings", "suite='metaworld' (this run: 'fetch')")
