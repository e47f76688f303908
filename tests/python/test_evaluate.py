"""The evaluation log: what an interrupted `pvrkit evaluate` leaves behind is
read back so that a re-run appends cleanly and skips what is done."""

from __future__ import annotations

import json

import pytest

from pvrkit_collect.errors import UsageError
from pvrkit_collect.evaluate import load_spec, read_log


def row(seed: int, **extra) -> dict:
    return {"run": "runs/a", "policy_sha256": "ab", "task": "drawer-open", "episode_seed": seed, "success": True, **extra}


def test_a_cut_off_last_line_is_dropped_from_the_file(tmp_path):
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps(row(1)) + "\n" + json.dumps(row(2)) + "\n" + '{"run": "runs/a", "pol')
    assert read_log(log, tmp_path) == {("runs/a", "ab", "drawer-open", None, 1), ("runs/a", "ab", "drawer-open", None, 2)}
    assert log.read_text().endswith("}\n"), "appends continue on a fresh line"
    assert read_log(tmp_path / "missing.jsonl", tmp_path) == set()


def test_rows_of_older_logs_name_runs_by_absolute_paths_and_read_as_relative_ones(tmp_path):
    out = tmp_path / "eval"
    out.mkdir()
    (tmp_path / "runs/a").mkdir(parents=True)
    log = out / "episodes.jsonl"
    log.write_text(json.dumps({**row(1), "run": str(tmp_path / "runs/a")}) + "\n" + json.dumps({**row(2), "run": "../runs/a"}) + "\n")
    assert read_log(log, out) == {("../runs/a", "ab", "drawer-open", None, 1), ("../runs/a", "ab", "drawer-open", None, 2)}


def test_a_line_that_is_not_a_row_is_refused_with_its_number(tmp_path):
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps(row(1)) + "\n" + '{"something": "else"}\n')
    with pytest.raises(UsageError, match="line 2"):
        read_log(log, tmp_path)


def test_tasks_and_chunk_executions_of_one_run_are_episodes_of_their_own(tmp_path):
    # A multi-task transformer, evaluated on two tasks and with two chunk executions.
    log = tmp_path / "episodes.jsonl"
    rows = [
        row(1, chunk_execution="receding"),
        row(1, task="bin-picking", chunk_execution="receding"),
        row(1, chunk_execution="open-loop"),
    ]
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert len(read_log(log, tmp_path)) == 3


def spec_file(tmp_path, **run):
    fields = {
        "run": "runs/a", "policy_sha256": "ab", "weights": None, "pvr": "pixels", "task": "drawer-open",
        "task_set": "drawer-open", "augmentation": "none", "seed": 0, "policy": "mlp", "chunk_execution": None,
        "cache_key_hash": "k", "camera": "corner", "image_size": 64, "render": "fast", "max_steps": 175, **run,
    }  # fmt: skip
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"runs": [fields], "episode_seeds": [1000000]}))
    return path


def test_a_spec_without_a_suite_is_metaworlds_and_one_without_a_device_runs_on_the_cpu(tmp_path):
    (run,), seeds, device, _ = load_spec(spec_file(tmp_path))
    assert run.suite == "metaworld" and seeds == [1000000] and device == "cpu"
    (run,), _, _, _ = load_spec(spec_file(tmp_path, suite="fetch", task="push", camera="overview"))
    assert run.suite == "fetch"
    path = spec_file(tmp_path)
    path.write_text(json.dumps({**json.loads(path.read_text()), "device": "cuda"}))
    assert load_spec(path)[2] == "cuda"


def test_a_spec_whose_task_is_not_its_suites_is_refused(tmp_path):
    with pytest.raises(UsageError, match="unknown task drawer-open in suite fetch.*valid tasks: pick-and-place, push, reach"):
        load_spec(spec_file(tmp_path, suite="fetch"))
    with pytest.raises(UsageError, match="unknown suite 'isaac'"):
        load_spec(spec_file(tmp_path, suite="isaac"))
