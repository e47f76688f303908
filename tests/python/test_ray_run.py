"""pvrkit_collect.ray_run's bookkeeping (the Ray side itself runs in tests/ray.rs)."""

import json

from pvrkit_collect import ray_run


def _plan(tmp_path, items):
    return {
        "items": [{"id": i, "stage": "train", "needs": needs} for i, needs in items],
        "logs": str(tmp_path / "logs"),
        "status_file": str(tmp_path / "status.json"),
        "out": str(tmp_path),
    }


def test_an_item_is_ready_once_everything_it_needs_is_done(tmp_path):
    run = ray_run.Run(_plan(tmp_path, [("a", []), ("b", ["a"]), ("c", ["a", "b"])]), ["node"])
    assert run.ready() == ["a"]
    run.state["a"] = "done"
    assert run.ready() == ["b"]
    run.state["b"] = "submitted"
    assert run.ready() == []
    run.state["b"] = "done"
    assert run.ready() == ["c"]


def test_a_failed_item_blocks_what_needs_it_directly_or_not_and_nothing_else(tmp_path):
    items = [("encode", []), ("train", ["encode"]), ("evaluate", ["train"]), ("other", [])]
    run = ray_run.Run(_plan(tmp_path, items), ["node"])
    run.state["encode"] = "failed"
    assert sorted(run.block_dependents("encode")) == [("evaluate", "encode"), ("train", "encode")]
    assert run.state["other"] == "left" and run.ready() == ["other"]


def test_a_running_item_is_seen_from_its_log_header_and_the_status_file_says_where(tmp_path):
    run = ray_run.Run(_plan(tmp_path, [("train/x", [])]), ["vm"])
    run.state["train/x"] = "submitted"
    log = ray_run.item_log(run.plan["logs"], "train/x")
    log.parent.mkdir(parents=True)
    log.write_text(f"{ray_run.TASK_HEADER}2026-12-16T17:00:00 on node-7 (worker pid 1): pvrkit ...\n")
    run.refresh_running()
    run.write_status()
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["items"]["train/x"] == {"stage": "train", "state": "running", "node": "node-7", "reason": None}
    assert status["nodes"] == ["vm"]


def test_an_address_that_is_not_host_port_is_refused(tmp_path):
    import argparse

    import pytest

    with pytest.raises(ray_run.UsageError, match="expected auto, HOST:PORT"):
        ray_run.connect(None, argparse.Namespace(address="nowhere", num_cpus=None))
