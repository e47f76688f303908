"""The choice of train seeds does not depend on the order results come in.

Pure bookkeeping, no simulator: results are delivered in many random orders,
to workers preferring random tasks, with fixed per-seed outcomes, and the
recorded seeds must always be the shortest prefix 0..k holding N successes.
"""

from __future__ import annotations

import random
from pathlib import Path

from pvrkit_collect.archive import ExistingEpisode
from pvrkit_collect.planner import Planner, max_train_tries
from pvrkit_collect.recording import RecordSettings

SETTINGS = RecordSettings(cameras=("corner",), image_size=64, max_steps=175, post_success_steps=0, render="fast")
FAILING = {1, 2, 5, 9}  # seeds whose expert "fails"


def run(order_seed: int, workers: int, wanted: int, existing=None, failing=FAILING, keep_failed=False):
    planner = Planner(Path("/archive"), ["a", "b"], wanted, 2, keep_failed, SETTINGS, existing or {})
    rng = random.Random(order_seed)
    running, recorded = [], []
    while True:
        # Workers ask for work that suits them (the task they hold): any task may be preferred.
        while len(running) < workers and (job := planner.next_job(prefer=rng.choice(["a", "b", None]))) is not None:
            running.append(job)
        if not running:
            break
        job = running.pop(rng.randrange(len(running)))  # any of them may finish first
        success = job.split == "test" or job.seed not in failing
        recorded.append((job.task, job.split if success else job.failed_split, job.seed))
        planner.done(job, success)
    assert planner.finished()
    return sorted(recorded), planner


def test_train_seeds_are_the_shortest_prefix_with_n_successes():
    expected, _ = run(0, workers=1, wanted=5)
    assert [seed for task, split, seed in expected if task == "a" and split == "train"] == [0, 3, 4, 6, 7]
    assert [seed for task, split, seed in expected if task == "a" and split == "failed"] == [1, 2, 5]
    assert [seed for task, split, seed in expected if task == "a" and split == "test"] == [1_000_000, 1_000_001]
    for order in range(50):
        for workers in (2, 3, 8):
            assert run(order, workers, wanted=5)[0] == expected


def test_keep_failed_puts_failures_in_train():
    recorded, _ = run(1, workers=2, wanted=2, keep_failed=True)
    assert [seed for task, split, seed in recorded if task == "a" and split == "train"] == [0, 1, 2, 3]


def test_tries_are_capped():
    recorded, planner = run(3, workers=4, wanted=2, failing=set(range(1000)))
    assert len([r for r in recorded if r[0] == "a" and r[1] == "failed"]) == max_train_tries(2)
    assert [(s.task, s.successes, s.tried) for s in planner.shortfalls()] == [("a", 0, 18), ("b", 0, 18)]


def test_complete_episodes_are_counted_not_recorded():
    existing = {
        ("a", "train", 0): ExistingEpisode(Path("a/train/0.mcap"), "train", True, 10, 1),
        ("a", "failed", 1): ExistingEpisode(Path("a/failed/1.mcap"), "failed", False, 10, 1),
        ("a", "test", 1_000_000): ExistingEpisode(Path("a/test/1000000.mcap"), "test", True, 10, 1),
    }
    # Known before any work: a run with nothing left to record still reports them.
    assert len(Planner(Path("/archive"), ["a", "b"], 1, 1, False, SETTINGS, existing).skipped) == 2
    fresh, _ = run(0, workers=2, wanted=5)
    recorded, planner = run(0, workers=2, wanted=5, existing=existing)
    assert sorted(recorded + [("a", "train", 0), ("a", "failed", 1), ("a", "test", 1_000_000)]) == fresh
    assert len(planner.skipped) == 3
