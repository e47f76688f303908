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


def test_gpu_items_run_only_on_the_node_that_declares_a_gpu(tmp_path):
    """Placement on a two-node Ray (one machine): the second node declares a GPU, as
    `ray start --num-gpus 1` lets a CPU machine do. Items with a share of a GPU run there
    only, two at a time; CPU items run anywhere."""
    import os
    import subprocess
    import sys

    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "num_gpus": 0})
    try:
        gpu_node = cluster.add_node(num_cpus=2, num_gpus=1)
        cluster.wait_for_nodes()
        report = (
            "import os, pathlib, sys; pathlib.Path(sys.argv[1]).write_text("
            "os.environ['PVRKIT_RAY_NODE_ID'] + ' ' + os.environ.get('CUDA_VISIBLE_DEVICES', '-'))"
        )

        def item(item_id, gpus):
            return {
                "id": item_id, "stage": "encode" if gpus else "metrics", "needs": [], "num_cpus": 0.5,
                "num_gpus": gpus, "argv": [sys.executable, "-c", report, str(tmp_path / f"{item_id}.where")],
                "cwd": str(tmp_path), "env": {},
            }  # fmt: skip

        items = [item(f"gpu{i}", 0.5) for i in range(4)] + [item(f"cpu{i}", 0.0) for i in range(4)]
        plan = {
            "study": "s.toml", "out": str(tmp_path), "logs": str(tmp_path / "logs"),
            "status_file": str(tmp_path / "status.json"), "max_retries": 0, "items": items,
        }  # fmt: skip
        (tmp_path / "plan.json").write_text(json.dumps(plan))
        driver = subprocess.run(
            [sys.executable, "-m", "pvrkit_collect", "ray-run", "--plan", str(tmp_path / "plan.json")]
            + ["--address", cluster.address],
            capture_output=True, text=True, timeout=300, env={**os.environ, "RAY_ADDRESS": ""},
        )  # fmt: skip
        assert driver.returncode == 0, driver.stderr + driver.stdout
        where = {i["id"]: (tmp_path / f"{i['id']}.where").read_text().split() for i in items}
        for i in range(4):
            node, visible = where[f"gpu{i}"]
            assert node == gpu_node.node_id, f"gpu{i} ran on a node without a GPU"
            assert visible == "0", "Ray hands the task its GPU"
        assert {where[f"cpu{i}"][0] for i in range(4)} <= {gpu_node.node_id, cluster.head_node.node_id}
    finally:
        cluster.shutdown()
