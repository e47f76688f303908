"""The evaluation log: what an interrupted `pvrkit evaluate` leaves behind is
read back so that a re-run appends cleanly and skips what is done."""

from __future__ import annotations

import json

import pytest

from pvrkit_collect.errors import UsageError
from pvrkit_collect.evaluate import read_log


def row(seed: int, **extra) -> dict:
    return {"run": "runs/a", "policy_sha256": "ab", "task": "drawer-open", "episode_seed": seed, "success": True, **extra}


def test_a_cut_off_last_line_is_dropped_from_the_file(tmp_path):
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps(row(1)) + "\n" + json.dumps(row(2)) + "\n" + '{"run": "runs/a", "pol')
    assert read_log(log) == {("runs/a", "ab", "drawer-open", None, 1), ("runs/a", "ab", "drawer-open", None, 2)}
    assert log.read_text().endswith("}\n"), "appends continue on a fresh line"
    assert read_log(tmp_path / "missing.jsonl") == set()


def test_a_line_that_is_not_a_row_is_refused_with_its_number(tmp_path):
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps(row(1)) + "\n" + '{"something": "else"}\n')
    with pytest.raises(UsageError, match="line 2"):
        read_log(log)


def test_tasks_and_chunk_executions_of_one_run_are_episodes_of_their_own(tmp_path):
    # A multi-task transformer, evaluated on two tasks and with two chunk executions.
    log = tmp_path / "episodes.jsonl"
    rows = [
        row(1, chunk_execution="receding"),
        row(1, task="bin-picking", chunk_execution="receding"),
        row(1, chunk_execution="open-loop"),
    ]
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert len(read_log(log)) == 3
