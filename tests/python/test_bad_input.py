"""Bad input is refused before any work: `error: ...` on stderr, exit code 2."""

from __future__ import annotations

from conftest import TASK, collect, record_args


def refused(result, *fragments):
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("error:"), result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    for fragment in fragments:
        assert fragment in result.stderr, result.stderr


def test_unknown_task_lists_the_valid_ones(tmp_path, descriptor_set):
    result = collect(*record_args(tmp_path / "out", descriptor_set, tasks=f"{TASK},open-the-fridge"))
    refused(result, "unknown task open-the-fridge", "valid tasks:", "assembly", "drawer-open", "shelf-place")
    assert not (tmp_path / "out").exists()


def test_v3_suffix_gets_a_hint(tmp_path, descriptor_set):
    refused(collect(*record_args(tmp_path / "out", descriptor_set, tasks="drawer-open-v3")), "without the -v3 suffix")


def test_unknown_camera_lists_the_models_cameras(tmp_path, descriptor_set):
    result = collect(*record_args(tmp_path / "out", descriptor_set, cameras="corner,nosecam"))
    refused(result, "unknown camera nosecam", "corner2", "topview", "gripperPOV")
    assert not (tmp_path / "out").exists()


def test_unwritable_output_directory(tmp_path, descriptor_set):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    refused(collect(*record_args(blocker / "archive", descriptor_set)), "output directory", str(blocker / "archive"))


def test_bad_descriptor_set(tmp_path):
    junk = tmp_path / "junk.fds"
    junk.write_bytes(b"\xff\xff not protobuf")
    refused(collect(*record_args(tmp_path / "out", junk)), "descriptor-set")
    refused(collect(*record_args(tmp_path / "out", tmp_path / "missing.fds")), "cannot read --descriptor-set")


def test_bad_numbers_and_choices(tmp_path, descriptor_set):
    refused(collect(*record_args(tmp_path, descriptor_set, max_steps=501)), "MetaWorld's limit")
    refused(collect(*record_args(tmp_path, descriptor_set, image_size=0)), "--image-size")
    refused(collect(*record_args(tmp_path, descriptor_set, render="ultra")), "--render")
    refused(collect("record", "--out", str(tmp_path)), "--descriptor-set")


def test_settings_must_match_an_existing_archive(tmp_path, descriptor_set):
    first = collect(*record_args(tmp_path, descriptor_set, train_episodes=0, test_episodes=1, max_steps=3))
    assert first.returncode == 0, first.stderr
    result = collect(*record_args(tmp_path, descriptor_set, train_episodes=0, test_episodes=1, max_steps=3, image_size=32))
    refused(result, "recorded with other settings", "image_width='64' (this run: '32')")
