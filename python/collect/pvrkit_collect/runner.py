"""A recording run: the planner's episodes through the worker pool, with the
progress bar, the warnings for tasks short of train episodes, and the summary.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .archive import remove_stale_partials
from .errors import EXIT_INTERRUPTED, EXIT_OK
from .planner import Planner
from .pool import WorkerPool, worker_environment
from .progress import ProgressBar, RunTotals
from .recording import EpisodeJob, EpisodeResult, worker_record, worker_setup, worker_teardown


def archive_bytes(archive: Path) -> int:
    return sum(path.stat().st_size for path in archive.glob("*/*/*.mcap"))


def run_recording(planner: Planner, archive: Path, tasks: list[str], descriptor_set: str, workers: int) -> int:
    totals = RunTotals()
    expected = planner.expected_jobs()
    bar = ProgressBar(totals, expected)
    processes = min(workers, expected)
    try:
        if processes > 0:
            with WorkerPool(
                processes,
                setup=worker_setup,
                setup_args=(descriptor_set,),
                handler=worker_record,
                teardown=worker_teardown,
                environment=worker_environment(processes),
            ) as pool:

                def on_result(job: EpisodeJob, result: EpisodeResult) -> None:
                    planner.done(job, result.success)
                    totals.add(result.success, result.frames, result.size)
                    bar.grow(totals.episodes + planner.running + planner.expected_jobs())
                    outcome = f"success at step {result.first_success_step}" if result.success else "expert failed"
                    bar.update(f"{job.task}/{result.split}/{job.seed}: {result.length} steps, {outcome}")

                def next_job(previous: EpisodeJob | None) -> EpisodeJob | None:
                    return planner.next_job(prefer=previous.task if previous else None)

                pool.run(next_job, on_result)
    except KeyboardInterrupt:
        bar.close()
        # The pool has stopped its workers; what they were writing is partial.
        remove_stale_partials(archive, tasks)
        print(
            f"interrupted: {totals.episodes} episodes recorded and complete this run; "
            "the episodes in progress were discarded; run the same command again to record the rest",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    bar.close()
    for shortfall in planner.shortfalls():
        print(
            f"warning: {shortfall.task}: only {shortfall.successes} of {shortfall.wanted} train episodes succeeded "
            f"after trying {shortfall.tried} seeds (the limit); the failed seeds are kept "
            "(see failed/ or --keep-failed); check the task, or raise --max-steps",
            file=sys.stderr,
        )
    totals.skipped = len(planner.skipped)  # complete only now: a failure can lead to a seed done earlier
    print(totals.summary(archive_bytes(archive)), file=sys.stderr)
    return EXIT_OK
