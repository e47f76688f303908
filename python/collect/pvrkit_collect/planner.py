"""Which episodes to record: the seeds, and when to try more train seeds.

Train seeds are 0, 1, 2, ... per task; a seed whose expert fails is kept (in
`failed/`, or `train/` with --keep-failed) and the next seed is tried, until
the task has N successful train episodes or `max_train_tries(N)` seeds have
been tried. Test seeds 1000000, ... are all recorded.

Deterministic under parallelism: a new train seed is handed out only while
`successes + in flight < N`, so however the workers' results interleave, the
recorded train seeds are exactly the shortest prefix 0..k of seeds holding N
successes (or the first `max_train_tries(N)` seeds). Results arrive in any
order; decisions depend only on counts, never on timing.

Episodes already complete in the archive are not recorded again; they count
with the outcome stored in their file.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

from .archive import TEST_SEED_START, TRAIN_SEED_START, ExistingEpisode
from .recording import EpisodeJob, RecordSettings


def max_train_tries(wanted: int) -> int:
    """How many train seeds a task may try for `wanted` successes.

    The scripted experts succeed on most seeds; 4N + 10 leaves room for a bad
    streak yet bounds a task whose expert (or a too small --max-steps) fails
    every time.
    """
    return 4 * wanted + 10


@dataclass
class TaskProgress:
    """Train-seed bookkeeping of one task."""

    next_seed: int = TRAIN_SEED_START
    tried: int = 0
    successes: int = 0
    in_flight: int = 0


@dataclass
class Shortfall:
    task: str
    successes: int
    wanted: int
    tried: int


class Planner:
    def __init__(
        self,
        archive: Path,
        tasks: list[str],
        train_episodes: int,
        test_episodes: int,
        keep_failed: bool,
        settings: RecordSettings,
        existing: dict[tuple[str, str, int], ExistingEpisode],
    ):
        self._archive = archive
        self._tasks = list(tasks)
        self._wanted = train_episodes
        self._keep_failed = keep_failed
        self._settings = settings
        self._existing = existing
        self._train = {task: TaskProgress() for task in self._tasks}
        self.skipped: list[ExistingEpisode] = []
        self.running = 0  # jobs handed out and not yet done
        self._test = {task: deque() for task in self._tasks}
        for task in self._tasks:
            for seed in range(TEST_SEED_START, TEST_SEED_START + test_episodes):
                found = existing.get((task, "test", seed))
                if found:
                    self.skipped.append(found)
                else:
                    self._test[task].append(self._job(task, "test", seed))
            self._take_existing(task)

    def expected_jobs(self) -> int:
        """Jobs not yet handed out, if every expert succeeds from here on (the
        progress bar's total; it grows when experts fail)."""
        jobs = sum(len(queue) for queue in self._test.values())
        for task, progress in self._train.items():
            needed = self._wanted - progress.successes - progress.in_flight
            seed, tried = progress.next_seed, progress.tried
            while needed > 0 and tried < max_train_tries(self._wanted):
                found = self._existing.get((task, "train", seed)) or self._existing.get((task, "failed", seed))
                if found is None:
                    jobs += 1
                    needed -= 1
                else:
                    needed -= found.success
                seed, tried = seed + 1, tried + 1
        return jobs

    def next_job(self, prefer: str | None = None) -> EpisodeJob | None:
        """The next episode to record, or None if none is needed until results come in.

        Train seeds come first: they may call for further seeds, and finding
        that out early keeps the workers busy to the end. Among tasks, `prefer`
        (the task the asking worker recorded last, whose GL context it still
        holds) comes first. Which task goes first never changes which seeds
        are recorded: each task's seeds depend on its own results alone.
        """
        tasks = self._tasks if prefer not in self._train else [prefer, *(t for t in self._tasks if t != prefer)]
        for task in tasks:
            progress = self._train[task]
            self._take_existing(task)
            if self._needs_train_seed(progress):
                seed = progress.next_seed
                progress.next_seed += 1
                progress.tried += 1
                progress.in_flight += 1
                self.running += 1
                return self._job(task, "train", seed)
        for task in tasks:
            if self._test[task]:
                self.running += 1
                return self._test[task].popleft()
        return None

    def done(self, job: EpisodeJob, success: bool) -> None:
        self.running -= 1
        if job.split == "train":
            progress = self._train[job.task]
            progress.in_flight -= 1
            progress.successes += success

    def finished(self) -> bool:
        """Nothing in flight and nothing left to hand out (call after next_job() returned None)."""
        return not any(self._test.values()) and all(
            p.in_flight == 0 and not self._needs_train_seed(p) for p in self._train.values()
        )

    def shortfalls(self) -> list[Shortfall]:
        """Tasks that ran out of train seeds before reaching N successes."""
        return [
            Shortfall(task, p.successes, self._wanted, p.tried)
            for task, p in self._train.items()
            if p.successes < self._wanted
        ]

    def _take_existing(self, task: str) -> None:
        """Counts the task's next train seeds that an earlier run completed (in
        train/ or failed/), as long as the task still needs seeds."""
        progress = self._train[task]
        while self._needs_train_seed(progress):
            seed = progress.next_seed
            found = self._existing.get((task, "train", seed)) or self._existing.get((task, "failed", seed))
            if found is None:
                return
            self.skipped.append(found)
            progress.next_seed += 1
            progress.tried += 1
            progress.successes += found.success

    def _needs_train_seed(self, progress: TaskProgress) -> bool:
        return progress.successes + progress.in_flight < self._wanted and progress.tried < max_train_tries(self._wanted)

    def _job(self, task: str, split: str, seed: int) -> EpisodeJob:
        failed_split = "test" if split == "test" else ("train" if self._keep_failed else "failed")
        return EpisodeJob(
            task=task,
            split=split,
            failed_split=failed_split,
            seed=seed,
            archive=self._archive,
            settings=self._settings,
        )
